//! The HTTP service over loopback with a real client: valid queries, malformed requests,
//! backend failures and a bounded burst.

mod common;

use std::sync::atomic::Ordering;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use common::{client, error_json, file_part, fixed_localization, png, points, valid_form, Fake, Mode, TestServer};
use magvlaq_serve::{Localization, ServeConfig};
use reqwest::blocking::multipart::{Form, Part};

/// A configuration on a free loopback port.
fn cfg() -> ServeConfig {
    ServeConfig::new(std::net::SocketAddr::from(([127, 0, 0, 1], 0)))
}

fn fast_server(mode: Mode) -> (Arc<Fake>, TestServer) {
    let fake = Fake::new(mode, Duration::ZERO);
    let server = TestServer::start(fake.clone(), cfg());
    (fake, server)
}

#[test]
fn valid_query_round_trips_and_reaches_the_backend() {
    let (fake, server) = fast_server(Mode::Ok);
    let http = client();
    let form = Form::new()
        .part("image", file_part(png(8, 4), "left.png"))
        .part("image", file_part(png(6, 4), "right.png"))
        .part("points", file_part(points(10, 4), "scan.bin"))
        .text("k", "3")
        .text("heading", "-1.571");
    let response = http.post(server.url("/localize")).multipart(form).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
    let got: Localization = response.json().expect("Localization JSON");
    assert_eq!(got, fixed_localization(3, true, true));

    // Points in another format, no image, default k.
    let form = Form::new().part("points", file_part(points(7, 5), "scan.pcd.bin")).text("points_format", "nuscenes5");
    let response = http.post(server.url("/localize")).multipart(form).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
    let got: Localization = response.json().expect("Localization JSON");
    assert_eq!(got.hits.len(), magvlaq_serve::DEFAULT_K);
    assert!(!got.camera && got.lidar);

    // Image only.
    let form = Form::new().part("image", Part::bytes(png(5, 3)));
    let response = http.post(server.url("/localize")).multipart(form).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);

    let seen = fake.seen();
    assert_eq!(seen.len(), 3);
    let seen_of = |images, points, k, heading_mrad| common::Seen { images, points, k, heading_mrad };
    assert_eq!(seen[0], seen_of(vec![(8, 4), (6, 4)], Some(10), 3, Some(-1571)));
    assert_eq!(seen[1], seen_of(vec![], Some(7), magvlaq_serve::DEFAULT_K, None));
    assert_eq!(seen[2], seen_of(vec![(5, 3)], None, magvlaq_serve::DEFAULT_K, None));
    assert_eq!(server.stop(), Ok(()), "graceful shutdown");
}

#[test]
fn health_reports_counters_and_backend() {
    let (_fake, server) = fast_server(Mode::Ok);
    let response = client().get(server.url("/health")).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
    let v: serde_json::Value = response.json().expect("JSON");
    assert_eq!(v["status"], "ok");
    assert_eq!(v["in_flight"], 0);
    assert_eq!(v["queued"], 0);
    assert_eq!(v["backend"], "fake");
    assert_eq!(v["index_rows"], 1234);
    assert_eq!(v["max_k"], common::FAKE_MAX_K);
}

/// Sends a raw body with a content type.
fn post_raw(server: &TestServer, content_type: &str, body: Vec<u8>) -> reqwest::blocking::Response {
    client().post(server.url("/localize")).header("content-type", content_type).body(body).send().expect("request")
}

#[test]
fn malformed_requests_get_json_errors() {
    let (fake, server) = fast_server(Mode::Ok);
    let http = client();
    let send = |form: Form| http.post(server.url("/localize")).multipart(form).send().expect("request");

    // Garbage with a multipart content type.
    error_json(post_raw(&server, "multipart/form-data; boundary=XYZ", b"this is not multipart".to_vec()), 400);
    // Missing boundary.
    error_json(post_raw(&server, "multipart/form-data", b"--XYZ\r\n\r\n--XYZ--\r\n".to_vec()), 400);
    // Truncated multipart (no closing boundary).
    let truncated = b"--XYZ\r\ncontent-disposition: form-data; name=\"k\"\r\n\r\n3".to_vec();
    error_json(post_raw(&server, "multipart/form-data; boundary=XYZ", truncated), 400);
    // No fields at all.
    let msg = error_json(post_raw(&server, "multipart/form-data; boundary=XYZ", b"--XYZ--\r\n".to_vec()), 400);
    assert!(msg.contains("neither"), "{msg}");
    // Not multipart.
    error_json(post_raw(&server, "application/json", b"{}".to_vec()), 415);
    // Only a k.
    error_json(send(Form::new().text("k", "3")), 400);
    // A heading that is not a finite angle, or given twice.
    let msg = error_json(send(common::valid_form().text("heading", "NaN")), 400);
    assert!(msg.contains("heading"), "{msg}");
    let msg = error_json(send(common::valid_form().text("heading", "1").text("heading", "2")), 400);
    assert!(msg.contains("more than once"), "{msg}");
    // Undecodable image.
    let msg = error_json(send(Form::new().part("image", file_part(b"GIF89a nope".to_vec(), "x.gif"))), 400);
    assert!(msg.contains("x.gif"), "{msg}");
    // Points length not a multiple of the record (xyzi: 16 bytes).
    let msg = error_json(send(Form::new().part("points", file_part(points(3, 4)[..47].to_vec(), "s.bin"))), 400);
    assert!(msg.contains("47"), "{msg}");
    // Right length for xyzi, wrong for xyz.
    error_json(send(Form::new().part("points", Part::bytes(points(2, 4))).text("points_format", "xyz")), 400);
    // Unknown points format.
    error_json(send(Form::new().part("points", Part::bytes(points(2, 4))).text("points_format", "las")), 400);
    // Empty scan.
    error_json(send(Form::new().part("points", Part::bytes(Vec::new()))), 400);
    // Bad k values.
    for k in ["0", "21", "abc", "-3", "1.5", ""] {
        let msg = error_json(send(valid_form().text("k", k)), 400);
        assert!(msg.contains("`k`"), "k={k}: {msg}");
    }
    // Repeated single-valued field.
    error_json(send(valid_form().text("k", "2").text("k", "3")), 400);
    // Unknown field.
    let msg = error_json(send(valid_form().text("colour", "blue")), 400);
    assert!(msg.contains("colour"), "{msg}");
    // Wrong method, unknown route.
    error_json(http.get(server.url("/localize")).send().expect("request"), 405);
    error_json(http.post(server.url("/health")).send().expect("request"), 405);
    error_json(http.get(server.url("/nope")).send().expect("request"), 404);

    // None of them reached the backend.
    assert_eq!(fake.calls.load(Ordering::SeqCst), 0);
    assert_eq!(client().get(server.url("/health")).send().expect("request").status().as_u16(), 200);
}

#[test]
fn oversized_body_gets_413_not_a_reset() {
    let fake = Fake::new(Mode::Ok, Duration::ZERO);
    let limit = 16 * 1024;
    let server = TestServer::start(fake.clone(), ServeConfig { max_body_bytes: limit, ..cfg() });
    let http = client();
    // Just over the limit, well over it, and announced far over it (answered without draining).
    for size in [limit + 1, 3 * limit / 2, 200 * limit] {
        let form = Form::new().part("image", file_part(vec![0u8; size], "big.png"));
        let result = http.post(server.url("/localize")).multipart(form).send();
        match result {
            Ok(response) => {
                error_json(response, 413);
            }
            // Far over the limit the server may close before the client finished sending.
            Err(e) => assert!(size > 2 * limit, "size {size}: {e}"),
        }
    }
    // A body under the limit still works.
    let response = http.post(server.url("/localize")).multipart(valid_form()).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
    assert_eq!(fake.calls.load(Ordering::SeqCst), 1);
}

#[test]
fn backend_errors_and_panics_become_json() {
    let (_fake, server) = fast_server(Mode::Internal);
    let msg = error_json(client().post(server.url("/localize")).multipart(valid_form()).send().expect("request"), 500);
    assert!(msg.contains("on fire"), "{msg}");

    let (_fake, server) = fast_server(Mode::BadInput);
    let msg = error_json(client().post(server.url("/localize")).multipart(valid_form()).send().expect("request"), 400);
    assert!(msg.contains("too dark"), "{msg}");

    let (fake, server) = fast_server(Mode::Panic);
    for _ in 0..3 {
        let msg =
            error_json(client().post(server.url("/localize")).multipart(valid_form()).send().expect("request"), 500);
        assert!(msg.contains("panicked"), "{msg}");
    }
    assert_eq!(fake.calls.load(Ordering::SeqCst), 3);
    let response = client().get(server.url("/health")).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
    let v: serde_json::Value = response.json().expect("JSON");
    assert_eq!(v["in_flight"], 0, "a panicking job released its worker");
}

#[test]
fn slow_localisation_times_out_with_504() {
    let fake = Fake::new(Mode::Ok, Duration::from_millis(800));
    let cfg = ServeConfig { request_timeout: Duration::from_millis(200), max_concurrent: 1, max_queued: 4, ..cfg() };
    let server = TestServer::start(fake.clone(), cfg);
    let start = Instant::now();
    error_json(client().post(server.url("/localize")).multipart(valid_form()).send().expect("request"), 504);
    assert!(start.elapsed() < Duration::from_millis(700), "answered at the deadline, not when the job ended");
    // The only worker is still busy with the orphaned job: the next request waits for it
    // and gives up with 503 + Retry-After.
    let response = client().post(server.url("/localize")).multipart(valid_form()).send().expect("request");
    assert!(response.headers().contains_key("retry-after"));
    error_json(response, 503);
    let v: serde_json::Value = client().get(server.url("/health")).send().expect("request").json().expect("JSON");
    assert_eq!(v["in_flight"], 1, "the orphaned job still holds its worker");
    assert_eq!(fake.max_running.load(Ordering::SeqCst), 1);
}

#[test]
fn burst_is_bounded_and_every_request_is_answered() {
    const REQUESTS: usize = 48;
    const MAX_CONCURRENT: usize = 2;
    const MAX_QUEUED: usize = 4;
    let fake = Fake::new(Mode::Ok, Duration::from_millis(100));
    let cfg = ServeConfig { max_concurrent: MAX_CONCURRENT, max_queued: MAX_QUEUED, ..cfg() };
    let server = TestServer::start(fake.clone(), cfg);
    let url = server.url("/localize");
    let barrier = Arc::new(Barrier::new(REQUESTS));
    let start = Instant::now();
    let threads: Vec<_> = (0..REQUESTS)
        .map(|i| {
            let url = url.clone();
            let barrier = Arc::clone(&barrier);
            std::thread::spawn(move || {
                let http = client();
                let request = match i % 4 {
                    // Malformed: bad k.
                    1 => http.post(&url).multipart(valid_form().text("k", "0")),
                    // Malformed: garbage multipart.
                    3 => http.post(&url).header("content-type", "multipart/form-data; boundary=B").body("junk"),
                    _ => http.post(&url).multipart(valid_form()),
                };
                barrier.wait();
                let response = request.send().map_err(|e| format!("request {i}: {e}"))?;
                let status = response.status().as_u16();
                let retry_after = response.headers().contains_key("retry-after");
                let body: serde_json::Value =
                    response.json().map_err(|e| format!("request {i}: body is not JSON: {e}"))?;
                Ok::<_, String>((i, status, retry_after, body))
            })
        })
        .collect();
    let mut counts = std::collections::BTreeMap::<u16, usize>::new();
    let mut retry_after_503 = 0;
    for t in threads {
        let (i, status, retry_after, body) = t.join().expect("client thread").expect("every request is answered");
        *counts.entry(status).or_default() += 1;
        let valid = i % 4 == 0 || i % 4 == 2;
        match status {
            200 => assert!(valid, "request {i} is malformed but got 200"),
            400 => assert!(!valid, "request {i} is valid but got 400: {body}"),
            503 => {
                assert_eq!(body["status"], 503);
                retry_after_503 += usize::from(retry_after);
            }
            other => panic!("request {i}: unexpected status {other}: {body}"),
        }
    }
    let elapsed = start.elapsed();
    eprintln!("burst: {counts:?}, {retry_after_503} with Retry-After, max running {:?}, {elapsed:?}", fake.max_running);
    assert!(counts.get(&200).copied().unwrap_or(0) >= MAX_CONCURRENT, "{counts:?}");
    assert!(retry_after_503 > 0, "some 503s carry Retry-After: {counts:?}");
    assert!(fake.max_running.load(Ordering::SeqCst) <= MAX_CONCURRENT, "backend concurrency bound");
    assert!(elapsed < Duration::from_secs(8), "burst took {elapsed:?}");
    let v: serde_json::Value = client().get(server.url("/health")).send().expect("request").json().expect("JSON");
    assert_eq!((v["status"].as_str(), v["in_flight"].as_u64(), v["queued"].as_u64()), (Some("ok"), Some(0), Some(0)));
    // Still serving after the burst.
    let response = client().post(server.url("/localize")).multipart(valid_form()).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
}

#[test]
fn bind_refuses_bad_config_and_busy_port() {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    runtime.block_on(async {
        let fake: Arc<dyn magvlaq_serve::Backend> = Fake::new(Mode::Ok, Duration::ZERO);
        let zero = ServeConfig { max_concurrent: 0, ..cfg() };
        assert!(matches!(magvlaq_serve::bind(fake.clone(), zero).await, Err(magvlaq_serve::ServeError::Config(_))));
        let first = magvlaq_serve::bind(fake.clone(), cfg()).await.expect("binds a free port");
        assert_ne!(first.local_addr().port(), 0);
        let same = ServeConfig::new(first.local_addr());
        assert!(matches!(magvlaq_serve::bind(fake, same).await, Err(magvlaq_serve::ServeError::Bind { .. })));
    });
}

#[test]
fn raw_socket_abuse_does_not_kill_the_server() {
    use std::io::{Read, Write};
    let (fake, server) = fast_server(Mode::Ok);
    let connect = || {
        let stream = std::net::TcpStream::connect(server.addr).expect("connect");
        stream.set_read_timeout(Some(common::CLIENT_TIMEOUT)).expect("read timeout");
        stream
    };
    // Not HTTP at all: hyper answers 400 (or just closes).
    let mut s = connect();
    s.write_all(b"\x00\x01GARBAGE \xff\r\n\r\n").expect("write");
    let mut answer = Vec::new();
    let _ = s.read_to_end(&mut answer);
    assert!(answer.is_empty() || answer.starts_with(b"HTTP/1.1 400"), "{:?}", String::from_utf8_lossy(&answer));
    // A body announced longer than what is sent, then a hang-up.
    let mut s = connect();
    let head = format!(
        "POST /localize HTTP/1.1\r\nhost: {}\r\ncontent-type: multipart/form-data; boundary=B\r\ncontent-length: 5000\r\n\r\n",
        server.addr
    );
    s.write_all(head.as_bytes()).expect("write");
    s.write_all(b"--B\r\ncontent-disposition: form-data; name=\"image\"\r\n\r\nabc").expect("write");
    drop(s);
    // Connect and leave.
    drop(connect());
    std::thread::sleep(Duration::from_millis(50));
    let response = client().get(server.url("/health")).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
    assert_eq!(fake.calls.load(Ordering::SeqCst), 0);
    let response = client().post(server.url("/localize")).multipart(valid_form()).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
}

/// Reads what the server sends until it closes (or the read timeout), as text.
fn read_all(stream: &mut std::net::TcpStream) -> String {
    use std::io::Read;
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer);
    String::from_utf8_lossy(&answer).into_owned()
}

#[test]
fn slow_upload_gets_408_and_expect_continue_is_answered_early() {
    use std::io::Write;
    let fake = Fake::new(Mode::Ok, Duration::ZERO);
    let server = TestServer::start(fake.clone(), ServeConfig { request_timeout: Duration::from_millis(300), ..cfg() });
    let connect = || {
        let stream = std::net::TcpStream::connect(server.addr).expect("connect");
        stream.set_read_timeout(Some(Duration::from_secs(3))).expect("read timeout");
        stream
    };
    let head = |ctype: &str, extra: &str| {
        format!(
            "POST /localize HTTP/1.1\r\nhost: {}\r\ncontent-type: {ctype}\r\ncontent-length: 5000\r\n{extra}connection: close\r\n\r\n",
            server.addr
        )
    };
    // Half a body, then silence: 408 at the deadline.
    let mut s = connect();
    let start = Instant::now();
    s.write_all(head("multipart/form-data; boundary=B", "").as_bytes()).expect("write");
    s.write_all(b"--B\r\ncontent-disposition: form-data; name=\"image\"\r\n\r\nabc").expect("write");
    let answer = read_all(&mut s);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("\"status\":408"), "{answer}");
    assert!(start.elapsed() < Duration::from_secs(2), "{:?}", start.elapsed());
    // A client waiting for 100 Continue gets the refusal without sending its body.
    let mut s = connect();
    s.write_all(head("application/json", "expect: 100-continue\r\n").as_bytes()).expect("write");
    let answer = read_all(&mut s);
    assert!(answer.starts_with("HTTP/1.1 415"), "{answer}");
    assert!(!answer.contains("100 Continue"), "{answer}");
    assert_eq!(client().get(server.url("/health")).send().expect("request").status().as_u16(), 200);
    assert_eq!(fake.calls.load(Ordering::SeqCst), 0);
}
