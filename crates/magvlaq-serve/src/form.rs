//! The `POST /localize` form: parsing and checking the multipart fields.

use axum::extract::multipart::{Multipart, MultipartError};
use axum::http::StatusCode;
use magvlaq_data::types::PointFormat;

use crate::api_error::ApiError;

/// Field holding one camera image (repeatable).
pub(crate) const FIELD_IMAGE: &str = "image";
/// Field holding the LiDAR scan.
pub(crate) const FIELD_POINTS: &str = "points";
/// Text field naming the scan's record format.
pub(crate) const FIELD_POINTS_FORMAT: &str = "points_format";
/// Text field with the number of tiles to return.
pub(crate) const FIELD_K: &str = "k";
/// Text field with the vehicle heading (rad, east = 0, counter-clockwise), needed with
/// the scan by models that read north-up scans.
pub(crate) const FIELD_HEADING: &str = "heading";
/// The fields a form may have.
const KNOWN_FIELDS: [&str; 5] = [FIELD_IMAGE, FIELD_POINTS, FIELD_POINTS_FORMAT, FIELD_K, FIELD_HEADING];
/// Scan format when the form has no `points_format` (a KITTI velodyne `.bin`).
pub(crate) const DEFAULT_POINT_FORMAT: PointFormat = PointFormat::Xyzi;
/// Longest text field accepted, bytes.
const MAX_TEXT_FIELD_BYTES: usize = 64;
/// Longest field name or file name echoed back in an error, characters.
const MAX_ECHOED_CHARS: usize = 64;

/// A parsed, checked form.
#[derive(Debug)]
pub(crate) struct LocalizeForm {
    /// `(name used in errors, encoded bytes)`, in the order given.
    pub images: Vec<(String, Vec<u8>)>,
    /// `(name used in errors, raw records)`.
    pub points: Option<(String, Vec<u8>)>,
    pub point_format: PointFormat,
    pub k: usize,
    pub heading: Option<f64>,
}

/// `s` cut to [`MAX_ECHOED_CHARS`], for error messages.
fn echo(s: &str) -> String {
    if s.chars().count() > MAX_ECHOED_CHARS {
        format!("{}...", s.chars().take(MAX_ECHOED_CHARS).collect::<String>())
    } else {
        s.to_string()
    }
}

/// A multipart parse error as a 4xx answer (the body is already in memory, so any failure
/// is the request's fault).
fn multipart_error(e: MultipartError) -> ApiError {
    let status = e.status();
    let status = if status.is_client_error() { status } else { StatusCode::BAD_REQUEST };
    ApiError::new(status, format!("malformed multipart body: {}", e.body_text()))
}

/// Parses a `points_format` value.
pub(crate) fn parse_point_format(s: &str) -> Result<PointFormat, ApiError> {
    s.parse().map_err(|_| {
        ApiError::bad_request(format!(
            "field `{FIELD_POINTS_FORMAT}`: unknown format `{}` (expected xyz, xyzi or nuscenes5)",
            echo(&s.trim().to_ascii_lowercase())
        ))
    })
}

/// Parses a `k` value against `1..=max_k`.
pub(crate) fn parse_k(s: &str, max_k: usize) -> Result<usize, ApiError> {
    let s = s.trim();
    let k: usize = s
        .parse()
        .map_err(|_| ApiError::bad_request(format!("field `{FIELD_K}`: `{}` is not a whole number", echo(s))))?;
    if k == 0 || k > max_k {
        return Err(ApiError::bad_request(format!("field `{FIELD_K}`: {k} is outside 1..={max_k}")));
    }
    Ok(k)
}

/// Parses a `heading` value (finite radians).
pub(crate) fn parse_heading(s: &str) -> Result<f64, ApiError> {
    let s = s.trim();
    match s.parse::<f64>() {
        Ok(h) if h.is_finite() => Ok(h),
        _ => Err(ApiError::bad_request(format!(
            "field `{FIELD_HEADING}`: `{}` is not a finite angle in radians",
            echo(s)
        ))),
    }
}

/// Reads a short text field.
async fn text_field(field: axum::extract::multipart::Field<'_>, name: &str) -> Result<String, ApiError> {
    let bytes = field.bytes().await.map_err(multipart_error)?;
    if bytes.len() > MAX_TEXT_FIELD_BYTES {
        return Err(ApiError::bad_request(format!(
            "field `{name}`: {} bytes, at most {MAX_TEXT_FIELD_BYTES} expected",
            bytes.len()
        )));
    }
    String::from_utf8(bytes.to_vec()).map_err(|_| ApiError::bad_request(format!("field `{name}` is not UTF-8 text")))
}

/// Refuses a second occurrence of a single-valued field.
fn once<T>(slot: &Option<T>, name: &str) -> Result<(), ApiError> {
    match slot {
        Some(_) => Err(ApiError::bad_request(format!("field `{name}` given more than once"))),
        None => Ok(()),
    }
}

/// Reads every field of the form and checks it: known field names, at least an image or a
/// scan and at most `max_images` images, a scan length that is a whole number of records, a
/// valid format and `k`. The images are not decoded here (that is CPU work, done on a
/// worker).
pub(crate) async fn parse(
    mut multipart: Multipart,
    max_k: usize,
    default_k: usize,
    max_images: usize,
) -> Result<LocalizeForm, ApiError> {
    let mut images = Vec::new();
    let mut points: Option<(String, Vec<u8>)> = None;
    let mut point_format: Option<PointFormat> = None;
    let mut k: Option<usize> = None;
    let mut heading: Option<f64> = None;
    while let Some(field) = multipart.next_field().await.map_err(multipart_error)? {
        let name = field.name().unwrap_or_default().to_string();
        let file_name = field.file_name().map(echo);
        match name.as_str() {
            FIELD_IMAGE => {
                if images.len() == max_images {
                    return Err(ApiError::bad_request(format!(
                        "more than {max_images} `{FIELD_IMAGE}` fields; a request may carry at most {max_images} images"
                    )));
                }
                let label = match &file_name {
                    Some(f) => format!("image {} ({f})", images.len()),
                    None => format!("image {}", images.len()),
                };
                let bytes = field.bytes().await.map_err(multipart_error)?;
                images.push((label, bytes.to_vec()));
            }
            FIELD_POINTS => {
                once(&points, FIELD_POINTS)?;
                let label = file_name.unwrap_or_else(|| FIELD_POINTS.to_string());
                let bytes = field.bytes().await.map_err(multipart_error)?;
                points = Some((label, bytes.to_vec()));
            }
            FIELD_POINTS_FORMAT => {
                once(&point_format, FIELD_POINTS_FORMAT)?;
                point_format = Some(parse_point_format(&text_field(field, FIELD_POINTS_FORMAT).await?)?);
            }
            FIELD_K => {
                once(&k, FIELD_K)?;
                k = Some(parse_k(&text_field(field, FIELD_K).await?, max_k)?);
            }
            FIELD_HEADING => {
                once(&heading, FIELD_HEADING)?;
                heading = Some(parse_heading(&text_field(field, FIELD_HEADING).await?)?);
            }
            "" => return Err(ApiError::bad_request("a multipart field has no name")),
            other => {
                return Err(ApiError::bad_request(format!(
                    "unknown field `{}` (expected one of: {})",
                    echo(other),
                    KNOWN_FIELDS.join(", ")
                )))
            }
        }
    }
    let point_format = point_format.unwrap_or(DEFAULT_POINT_FORMAT);
    if images.is_empty() && points.is_none() {
        return Err(ApiError::bad_request(format!(
            "the form has neither an `{FIELD_IMAGE}` nor a `{FIELD_POINTS}` field"
        )));
    }
    if let Some((label, bytes)) = &points {
        let record = point_format.record_bytes();
        if bytes.is_empty() {
            return Err(ApiError::bad_request(format!("{label}: the scan is empty")));
        }
        if !bytes.len().is_multiple_of(record) {
            return Err(ApiError::bad_request(format!(
                "{label}: {} bytes is not a whole number of {record}-byte {point_format:?} records",
                bytes.len()
            )));
        }
    }
    let k = k.unwrap_or_else(|| default_k.clamp(1, max_k.max(1)));
    Ok(LocalizeForm { images, points, point_format, k, heading })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_k_and_format() {
        assert_eq!(parse_k(" 5 ", 10).ok(), Some(5));
        assert!(parse_k("0", 10).is_err());
        assert!(parse_k("11", 10).is_err());
        assert!(parse_k("-1", 10).is_err());
        assert!(parse_k("five", 10).is_err());
        assert_eq!(parse_heading(" -1.5 ").ok(), Some(-1.5));
        assert!(parse_heading("NaN").is_err());
        assert!(parse_heading("inf").is_err());
        assert!(parse_heading("north").is_err());
        assert_eq!(parse_point_format("XYZ").ok(), Some(PointFormat::Xyz));
        assert_eq!(parse_point_format("nuscenes5").ok(), Some(PointFormat::NuScenes5));
        assert!(parse_point_format("pcd").is_err());
    }

    #[test]
    fn echo_truncates() {
        let long = "x".repeat(200);
        assert_eq!(echo(&long).chars().count(), MAX_ECHOED_CHARS + 3);
        assert_eq!(echo("short"), "short");
    }
}
