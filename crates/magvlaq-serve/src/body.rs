//! Reading a request body under a size limit and a deadline, and draining what a refused
//! request still sends (so that the client reads our error answer instead of a connection
//! reset caused by unread data on a closed socket).

use std::pin::Pin;

use axum::body::{Body, HttpBody};
use tokio::time::Instant;

/// Why a body could not be read.
#[derive(Debug)]
pub(crate) enum BodyError {
    /// More than the limit arrived (or was announced).
    TooLarge,
    /// The deadline passed before the body was complete.
    Timeout,
    /// The connection failed mid-body.
    Failed(String),
}

/// The next data chunk, skipping trailers; `None` at the end of the body.
async fn next_chunk(body: &mut Body) -> Option<Result<axum::body::Bytes, axum::Error>> {
    loop {
        let frame = std::future::poll_fn(|cx| Pin::new(&mut *body).poll_frame(cx)).await?;
        match frame {
            Ok(frame) => {
                if let Ok(data) = frame.into_data() {
                    return Some(Ok(data));
                }
            }
            Err(e) => return Some(Err(e)),
        }
    }
}

/// Reads the whole body, refusing more than `limit` bytes. `expected` (the announced
/// `Content-Length`) only sizes the buffer.
pub(crate) async fn read_limited(
    body: &mut Body,
    limit: usize,
    expected: Option<u64>,
    deadline: Instant,
) -> Result<Vec<u8>, BodyError> {
    let capacity = expected.map_or(0, |n| usize::try_from(n).unwrap_or(usize::MAX).min(limit));
    let mut out = Vec::with_capacity(capacity);
    let read = async {
        while let Some(chunk) = next_chunk(body).await {
            let chunk = chunk.map_err(|e| BodyError::Failed(e.to_string()))?;
            if out.len() + chunk.len() > limit {
                return Err(BodyError::TooLarge);
            }
            out.extend_from_slice(&chunk);
        }
        Ok(())
    };
    match tokio::time::timeout_at(deadline, read).await {
        Ok(Ok(())) => Ok(out),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(BodyError::Timeout),
    }
}

/// Reads and discards up to `budget` more bytes of the body, stopping at its end, on an
/// error or at `deadline`. Returns whether the body was consumed to its end.
pub(crate) async fn drain(body: &mut Body, budget: usize, deadline: Instant) -> bool {
    let mut left = budget;
    let run = async {
        while let Some(chunk) = next_chunk(body).await {
            let Ok(chunk) = chunk else { return false };
            if chunk.len() > left {
                return false;
            }
            left -= chunk.len();
        }
        true
    };
    tokio::time::timeout_at(deadline, run).await.unwrap_or(false)
}
