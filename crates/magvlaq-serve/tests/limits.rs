//! Request limits, connection timeouts and a bounded shutdown: a client cannot make the
//! service decode huge images, hold connections forever or keep it from stopping.

mod common;

use std::io::Write;
use std::net::TcpStream;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use common::{client, error_json, file_part, png, valid_form, Fake, Mode, TestServer};
use magvlaq_serve::ServeConfig;
use reqwest::blocking::multipart::Form;

/// A configuration on a free loopback port.
fn cfg() -> ServeConfig {
    ServeConfig::new(std::net::SocketAddr::from(([127, 0, 0, 1], 0)))
}

/// Generous bound on "at once" for events the test expects within a short timeout.
const PROMPT: Duration = Duration::from_secs(3);

/// Reads until the server closes the connection; `None` if it is still open after `wait`.
fn closed_within(stream: &mut TcpStream, wait: Duration) -> Option<String> {
    use std::io::Read;
    stream.set_read_timeout(Some(wait)).expect("read timeout");
    let mut answer = Vec::new();
    match stream.read_to_end(&mut answer) {
        Ok(_) => Some(String::from_utf8_lossy(&answer).into_owned()),
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => Some(String::new()),
        Err(_) => None,
    }
}

#[test]
fn too_many_images_or_pixels_get_400_naming_the_limit() {
    let fake = Fake::new(Mode::Ok, Duration::ZERO);
    let server = TestServer::start(fake.clone(), ServeConfig { max_images: 3, max_pixels: 1_000, ..cfg() });
    let c = client();
    // Four images where three are allowed.
    let form = (0..4).fold(Form::new(), |f, i| f.part("image", file_part(png(4, 4), &format!("cam{i}.png"))));
    let e = error_json(c.post(server.url("/localize")).multipart(form).send().expect("request"), 400);
    assert!(e.contains("at most 3 images"), "{e}");
    // 20 x 30 + 20 x 30 = 1,200 pixels against 1,000: the second image is named.
    let form =
        Form::new().part("image", file_part(png(20, 30), "a.png")).part("image", file_part(png(20, 30), "b.png"));
    let e = error_json(c.post(server.url("/localize")).multipart(form).send().expect("request"), 400);
    assert!(e.contains("b.png") && e.contains("1200 pixels") && e.contains("at most 1000 pixels"), "{e}");
    assert_eq!(fake.calls.load(Ordering::SeqCst), 0, "refused before the backend");
    // Within both limits it is served, and /health states them.
    let form = Form::new().part("image", file_part(png(20, 30), "a.png"));
    assert_eq!(c.post(server.url("/localize")).multipart(form).send().expect("request").status().as_u16(), 200);
    let health: serde_json::Value = c.get(server.url("/health")).send().expect("request").json().expect("json");
    assert_eq!((health["max_images"].as_u64(), health["max_pixels"].as_u64()), (Some(3), Some(1000)));
}

#[test]
fn a_huge_image_in_a_small_body_is_refused_without_decoding() {
    let fake = Fake::new(Mode::Ok, Duration::ZERO);
    let server = TestServer::start(fake.clone(), cfg());
    // Three 36-megapixel PNGs of a few dozen KB each (the hostile request of issue 18).
    let big = {
        let mut out = std::io::Cursor::new(Vec::new());
        image::GrayImage::new(6000, 6000).write_to(&mut out, image::ImageFormat::Png).expect("encodes");
        out.into_inner()
    };
    assert!(big.len() < 1 << 20);
    let form = (0..3).fold(Form::new(), |f, i| f.part("image", file_part(big.clone(), &format!("big{i}.png"))));
    let e = error_json(client().post(server.url("/localize")).multipart(form).send().expect("request"), 400);
    assert!(e.contains("big0.png") && e.contains("36000000 pixels"), "{e}");
    assert_eq!(fake.calls.load(Ordering::SeqCst), 0);
}

#[test]
fn idle_and_half_sent_connections_are_closed() {
    let header_timeout = Duration::from_millis(300);
    let fake = Fake::new(Mode::Ok, Duration::ZERO);
    let server = TestServer::start(fake.clone(), ServeConfig { header_timeout, ..cfg() });
    // Connections that never send a byte.
    let mut idle: Vec<TcpStream> = (0..20).map(|_| TcpStream::connect(server.addr).expect("connect")).collect();
    // A request head cut off in the middle.
    let mut half = TcpStream::connect(server.addr).expect("connect");
    half.write_all(b"POST /localize HTTP/1.1\r\nhost: x\r\ncontent-type: multi").expect("write");
    // A keep-alive connection that served one request, then goes quiet.
    let mut kept = TcpStream::connect(server.addr).expect("connect");
    kept.write_all(b"GET /health HTTP/1.1\r\nhost: x\r\n\r\n").expect("write");
    let start = Instant::now();
    for s in idle.iter_mut().chain([&mut half]) {
        assert!(closed_within(s, PROMPT).is_some(), "a connection stayed open");
    }
    let answer = closed_within(&mut kept, PROMPT).expect("the idle keep-alive connection is closed");
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    assert!(start.elapsed() >= header_timeout, "closed before the timeout: {:?}", start.elapsed());
    // The server itself is fine.
    let response = client().post(server.url("/localize")).multipart(valid_form()).send().expect("request");
    assert_eq!(response.status().as_u16(), 200);
}

#[test]
fn shutdown_is_bounded_by_the_grace_period() {
    // Long request and head timeouts: only the grace period can end the stuck request.
    let grace = Duration::from_millis(300);
    let long = Duration::from_secs(60);
    let fake = Fake::new(Mode::Ok, Duration::ZERO);
    let server = TestServer::start(
        fake,
        ServeConfig { request_timeout: long, header_timeout: long, shutdown_grace: grace, ..cfg() },
    );
    let mut stuck = TcpStream::connect(server.addr).expect("connect");
    stuck
        .write_all(
            b"POST /localize HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; boundary=B\r\ncontent-length: 5000\r\n\r\n--B\r\n",
        )
        .expect("write");
    let idle: Vec<TcpStream> = (0..10).map(|_| TcpStream::connect(server.addr).expect("connect")).collect();
    std::thread::sleep(Duration::from_millis(100));
    let start = Instant::now();
    server.stop().expect("the server stops cleanly");
    let took = start.elapsed();
    assert!(took >= grace && took < PROMPT, "stopped after {took:?} with a grace of {grace:?}");
    assert!(closed_within(&mut stuck, PROMPT).is_some(), "the stuck connection is closed");
    drop(idle);
}

#[test]
fn shutdown_lets_a_request_in_progress_finish() {
    let fake = Fake::new(Mode::Ok, Duration::from_millis(500));
    let server = TestServer::start(fake.clone(), ServeConfig { shutdown_grace: Duration::from_secs(5), ..cfg() });
    let url = server.url("/localize");
    let request = std::thread::spawn(move || client().post(url).multipart(valid_form()).send().map(|r| r.status()));
    // Wait until the backend has the query, then stop.
    let start = Instant::now();
    while fake.running.load(Ordering::SeqCst) == 0 && start.elapsed() < PROMPT {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(fake.running.load(Ordering::SeqCst), 1, "the request reached the backend");
    server.stop().expect("the server stops cleanly");
    let status = request.join().expect("client thread").expect("the request was answered");
    assert_eq!(status.as_u16(), 200);
}
