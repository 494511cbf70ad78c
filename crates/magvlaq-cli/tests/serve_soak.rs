//! A soak test of `magvlaq serve` on loopback, bounded in count and time: valid and
//! malformed requests from several threads at once, slow and idle clients, then SIGTERM
//! while slow clients still hold connections. Every answer must be JSON 2xx/4xx/503, the
//! server's RSS must stay under a stated bound, and it must exit within a stated time.
#![cfg(target_os = "linux")]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use magvlaq_model::burn::tensor::Device;
use magvlaq_model::checkpoint;
use magvlaq_model::config::ModelConfig;
use magvlaq_model::magvlaq::MagVlaq;
use magvlaq_synth::{generate, Preset, SynthConfig};
use reqwest::blocking::multipart::{Form, Part};

/// Requests each client thread sends (the run is bounded by count, and by time below).
const REQUESTS_PER_CLIENT: usize = 40;
/// Longest the request phase may run before the clients stop by themselves.
const SOAK_LIMIT: Duration = Duration::from_secs(60);
/// Client threads sending valid queries, and malformed ones.
const VALID_CLIENTS: usize = 3;
const MALFORMED_CLIENTS: usize = 3;
/// Connections that never send anything, and that send half a request.
const IDLE_CONNECTIONS: usize = 40;
const SLOW_CLIENTS: usize = 8;
/// The server's limits in this test.
const HEADER_TIMEOUT_S: u64 = 1;
const SHUTDOWN_GRACE_S: u64 = 2;
/// Bound on the server's resident memory over the whole run (the tiny model and index
/// take about 100 MB; a decoded-image flood would take gigabytes).
const MAX_RSS_BYTES: u64 = 600 << 20;
/// Bound on the time from SIGTERM to exit: the grace period, the runtime's 5 s wait for
/// localisations still on a worker, and slack.
const MAX_EXIT: Duration = Duration::from_secs(SHUTDOWN_GRACE_S + 5 + 3);

fn magvlaq() -> Command {
    Command::new(env!("CARGO_BIN_EXE_magvlaq"))
}

fn tiny_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml")
}

/// The resident set of process `pid`, bytes.
fn rss_bytes(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// A PNG of `w` x `h` grey pixels (small on disk at any size).
fn png(w: u32, h: u32) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image::GrayImage::new(w, h).write_to(&mut out, image::ImageFormat::Png).expect("png");
    out.into_inner()
}

/// Checks one answer: 2xx, 4xx or 503, with a JSON body. Returns the status.
fn check_answer(r: reqwest::Result<reqwest::blocking::Response>, what: &str) -> u16 {
    let r = r.unwrap_or_else(|e| panic!("{what}: no answer: {e}"));
    let status = r.status().as_u16();
    let body = r.text().unwrap_or_default();
    assert!(
        (200..300).contains(&status) || (400..500).contains(&status) || status == 503,
        "{what}: HTTP {status}: {body}"
    );
    assert!(serde_json::from_str::<serde_json::Value>(&body).is_ok(), "{what}: HTTP {status}, not JSON: {body}");
    status
}

/// Builds the tiny world, a random tiny model and the index of its test split.
fn fixture(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let world = dir.join("world");
    generate(&SynthConfig::preset(Preset::Tiny, 5), &world, &|_| {}).expect("world");
    std::fs::create_dir_all(dir.join("model")).unwrap();
    let cfg = ModelConfig::load(&tiny_config(), &["head.seed=3".to_string()]).unwrap();
    let device = Device::flex();
    let model = MagVlaq::new(&cfg, None, &device).unwrap();
    let ck = dir.join("model/model.safetensors");
    checkpoint::save(&model, &cfg, &ck).unwrap();
    let index = dir.join("index");
    let out = magvlaq()
        .args(["index", "build", "--dataset", "kitti360-ag", "--split", "test", "--checkpoint"])
        .arg(&ck)
        .arg("--root")
        .arg(&world)
        .arg("--out")
        .arg(&index)
        .output()
        .unwrap();
    assert!(out.status.success(), "index build: {}", String::from_utf8_lossy(&out.stderr));
    (world, ck, index)
}

#[test]
fn the_service_survives_a_mixed_load_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let (_world, ck, index) = fixture(dir.path());
    let mut child = magvlaq()
        .args(["serve", "--addr", "127.0.0.1:0", "--max-queued", "4", "--timeout-s", "20"])
        .args([
            "--header-timeout-s",
            &HEADER_TIMEOUT_S.to_string(),
            "--shutdown-grace-s",
            &SHUTDOWN_GRACE_S.to_string(),
        ])
        .arg("--index")
        .arg(&index)
        .arg("--checkpoint")
        .arg(&ck)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line.trim().rsplit(' ').next().unwrap().trim_start_matches("http://").to_string();
    let url = format!("http://{addr}/localize");

    // RSS sampler.
    let stop = Arc::new(AtomicBool::new(false));
    let max_rss = Arc::new(AtomicU64::new(0));
    let sampler = {
        let (stop, max_rss) = (stop.clone(), max_rss.clone());
        std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                if let Some(r) = rss_bytes(pid) {
                    max_rss.fetch_max(r, Ordering::SeqCst);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    let start = Instant::now();
    let mut threads = Vec::new();
    let scan: Vec<u8> = (0..600).flat_map(|i| ((i % 97) as f32 * 0.3 - 10.0).to_le_bytes()).collect();
    for c in 0..VALID_CLIENTS {
        let (url, scan) = (url.clone(), scan.clone());
        threads.push(std::thread::spawn(move || {
            let client = reqwest::blocking::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
            let mut ok = 0;
            for i in 0..REQUESTS_PER_CLIENT {
                if start.elapsed() > SOAK_LIMIT {
                    break;
                }
                let form = Form::new()
                    .part("image", Part::bytes(png(64 + i as u32, 48)).file_name("q.png"))
                    .part("points", Part::bytes(scan.clone()).file_name("q.bin"))
                    .text("points_format", "xyz")
                    .text("k", "3");
                if check_answer(client.post(&url).multipart(form).send(), &format!("valid {c}/{i}")) == 200 {
                    ok += 1;
                }
            }
            ok
        }));
    }
    for c in 0..MALFORMED_CLIENTS {
        let url = url.clone();
        threads.push(std::thread::spawn(move || {
            let client = reqwest::blocking::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
            for i in 0..REQUESTS_PER_CLIENT {
                if start.elapsed() > SOAK_LIMIT {
                    break;
                }
                let what = format!("malformed {c}/{i}");
                let r = match i % 6 {
                    // Three 36-megapixel PNGs in a small body (issue 18's memory flood).
                    0 => {
                        let big = png(6000, 6000);
                        let form = (0..3).fold(Form::new(), |f, j| {
                            f.part("image", Part::bytes(big.clone()).file_name(format!("big{j}.png")))
                        });
                        client.post(&url).multipart(form).send()
                    }
                    // Too many images.
                    1 => {
                        let form = (0..12).fold(Form::new(), |f, j| {
                            f.part("image", Part::bytes(png(8, 8)).file_name(format!("i{j}.png")))
                        });
                        client.post(&url).multipart(form).send()
                    }
                    // Not an image, a truncated scan, an unknown field.
                    2 => client
                        .post(&url)
                        .multipart(Form::new().part("image", Part::bytes(b"GIF89a junk".to_vec()).file_name("x.gif")))
                        .send(),
                    3 => client
                        .post(&url)
                        .multipart(Form::new().part("points", Part::bytes(vec![1, 2, 3, 4, 5]).file_name("s.bin")))
                        .send(),
                    4 => client.post(&url).multipart(Form::new().text("colour", "blue")).send(),
                    // Garbage with a multipart content type.
                    _ => client
                        .post(&url)
                        .header("content-type", "multipart/form-data; boundary=zz")
                        .body((0..2000).map(|k| (k * 31 % 251) as u8).collect::<Vec<u8>>())
                        .send(),
                };
                check_answer(r, &what);
            }
            0
        }));
    }
    // Slow clients: half a head, or a whole head and a trickle of body.
    let slow: Vec<_> = (0..SLOW_CLIENTS)
        .map(|i| {
            let mut s = TcpStream::connect(&addr).unwrap();
            if i % 2 == 0 {
                let _ = s.write_all(b"POST /localize HTTP/1.1\r\nhost: x\r\ncontent-ty");
            } else {
                let _ = s.write_all(
                    b"POST /localize HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; boundary=B\r\ncontent-length: 100000\r\n\r\n--B\r\n",
                );
            }
            s
        })
        .collect();
    let mut idle: Vec<TcpStream> = (0..IDLE_CONNECTIONS).map(|_| TcpStream::connect(&addr).unwrap()).collect();
    let valid_ok: usize = threads.into_iter().map(|t| t.join().expect("client thread")).sum();
    assert!(valid_ok > 0, "no valid query was answered 200");
    // The idle connections were closed by the head timeout meanwhile.
    for s in &mut idle {
        s.set_read_timeout(Some(Duration::from_secs(HEADER_TIMEOUT_S + 5))).unwrap();
        let mut buf = [0u8; 1];
        assert!(matches!(s.read(&mut buf), Ok(0) | Err(_)), "an idle connection is still open");
    }
    // SIGTERM with the slow clients still connected.
    let term = Instant::now();
    let killed = Command::new("kill").args(["-TERM", &pid.to_string()]).status().unwrap();
    assert!(killed.success());
    let exited = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if term.elapsed() > MAX_EXIT + Duration::from_secs(10) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let took = term.elapsed();
    stop.store(true, Ordering::SeqCst);
    sampler.join().unwrap();
    if exited.is_none() {
        let _ = child.kill();
    }
    drop(slow);
    let status = exited.expect("the server exited after SIGTERM");
    assert!(status.success(), "exit status {status}");
    assert!(took < MAX_EXIT, "exited {took:?} after SIGTERM (bound {MAX_EXIT:?})");
    let rss = max_rss.load(Ordering::SeqCst);
    assert!(rss > 0 && rss < MAX_RSS_BYTES, "peak RSS {} MB (bound {} MB)", rss >> 20, MAX_RSS_BYTES >> 20);
    eprintln!(
        "soak: {valid_ok} valid answers, peak RSS {} MB, exit {:.2} s after SIGTERM, {:.1} s in all",
        rss >> 20,
        took.as_secs_f64(),
        start.elapsed().as_secs_f64()
    );
}
