//! TLS on both listeners (`--tls-cert` / `--tls-key`) with a certificate made at test
//! time: HTTPS, the openpi websocket and gRPC (the Rust client) over it, plain text
//! refused, the handshake bounded by the header-read timeout without holding up other
//! clients, and the connection cap still evicting; then, from the binary, the refusals at
//! start and the warning for a listener open to the network with no API key.

mod common;

use std::io::{BufRead, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::openpi::{get, libero, pack, unpack};
use common::{rt, TestServer};
use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;
use vla_client::{Client, ClientConfig, ClientError, Image, Observation};

/// A self-signed certificate for `localhost` and 127.0.0.1, and its key, in a temporary
/// directory.
struct Cert {
    _dir: tempfile::TempDir,
    cert: PathBuf,
    key: PathBuf,
    pem: String,
    der: Vec<u8>,
}

fn cert() -> Cert {
    let names = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    let made = rcgen::generate_simple_self_signed(names).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.signing_key.serialize_pem()).unwrap();
    Cert {
        pem: made.cert.pem(),
        der: made.cert.der().to_vec(),
        _dir: dir,
        cert,
        key,
    }
}

fn tls_server(c: &Cert, extra: &[&str]) -> TestServer {
    let mut args = vec![
        "--tls-cert",
        c.cert.to_str().unwrap(),
        "--tls-key",
        c.key.to_str().unwrap(),
        "--max-request-bytes",
        "1000000",
    ];
    args.extend_from_slice(extra);
    TestServer::start(&args)
}

/// An HTTPS client trusting `c` alone, answering 4xx / 5xx rather than failing on them.
fn https(c: &Cert) -> ureq::Agent {
    let root = ureq::tls::Certificate::from_pem(c.pem.as_bytes()).unwrap();
    let roots = ureq::tls::RootCerts::Specific(Arc::new(vec![root]));
    let tls = ureq::tls::TlsConfig::builder().root_certs(roots).build();
    ureq::Agent::config_builder()
        .tls_config(tls)
        .http_status_as_error(false)
        .build()
        .into()
}

fn healthz(agent: &ureq::Agent, base: &str) -> Result<String, ureq::Error> {
    agent
        .get(format!("{base}/healthz"))
        .call()?
        .body_mut()
        .read_to_string()
}

/// A TLS connection to `addr` by hand (tokio-rustls), offering `alpn`.
async fn tls_connect(
    c: &Cert,
    addr: SocketAddr,
    alpn: &[&[u8]],
) -> tokio_rustls::client::TlsStream<tokio::net::TcpStream> {
    let mut roots = rustls::RootCertStore::empty();
    roots.add(c.der.clone().into()).unwrap();
    let provider = Arc::new(rustls::crypto::aws_lc_rs::default_provider());
    let mut config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    config.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let name = rustls_pki_types::ServerName::try_from("localhost").unwrap();
    let connector = tokio_rustls::TlsConnector::from(Arc::new(config));
    connector.connect(name, tcp).await.unwrap()
}

fn observation() -> Observation {
    let frame: Vec<u8> = (0..32 * 32 * 3).map(|i| (i % 251) as u8).collect();
    Observation::new("pick up the cube")
        .image("base_0_rgb", Image::rgb8(32, 32, &frame))
        .state(&[0.1, 0.2])
        .seed(3)
}

#[test]
fn https_websocket_and_grpc_over_tls_and_plain_text_refused() {
    let c = cert();
    let s = tls_server(&c, &[]);
    let base = format!("https://localhost:{}", s.http.port());
    assert_eq!(healthz(&https(&c), &base).unwrap(), "OK\n");
    let mut r = https(&c).get(format!("{base}/v1/metadata")).call().unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.body_mut().read_to_string().unwrap().contains("\"tiny\""));
    // A client that does not trust the certificate stops at the handshake.
    assert!(healthz(&common::agent(), &base).is_err());
    // Plain HTTP to the TLS port gets no answer.
    assert!(healthz(&common::agent(), &format!("http://{}", s.http)).is_err());

    rt().block_on(async {
        // Both protocols by ALPN, h2 preferred: gRPC needs it, websockets use HTTP/1.1.
        let h2 = tls_connect(&c, s.http, &[b"h2", b"http/1.1"]).await;
        assert_eq!(h2.get_ref().1.alpn_protocol(), Some(&b"h2"[..]));
        let h1 = tls_connect(&c, s.grpc, &[b"http/1.1"]).await;
        assert_eq!(h1.get_ref().1.alpn_protocol(), Some(&b"http/1.1"[..]));

        // The openpi websocket, upgraded over TLS.
        let tls = tls_connect(&c, s.http, &[b"http/1.1"]).await;
        let url = format!("wss://localhost:{}/", s.http.port());
        let (mut ws, _) = tokio_tungstenite::client_async(url, tls).await.unwrap();
        let Some(Ok(Message::Binary(meta))) = ws.next().await else {
            panic!("no metadata frame")
        };
        assert_eq!(get(&unpack(&meta), "model").as_str(), Some("tiny"));
        ws.send(Message::Binary(pack(&libero(2)).into()))
            .await
            .unwrap();
        let Some(Ok(Message::Binary(reply))) = ws.next().await else {
            panic!("no actions frame")
        };
        let actions = get(&unpack(&reply), "actions").clone();
        assert_eq!(get(&actions, "dtype").as_str(), Some("<f4"));

        // gRPC with the Rust client, trusting the certificate.
        let cfg =
            ClientConfig::new(format!("https://localhost:{}", s.grpc.port())).tls_ca(c.pem.clone());
        let client = Client::connect(cfg).await.unwrap();
        assert_eq!(client.metadata().await.unwrap().model, "tiny");
        let act = client.act("tls-robot", &observation()).await.unwrap();
        assert_eq!(act.chunk_index, 0);
        // The load tester's sessions, each on its own TLS connection.
        let mut load =
            vla_client::load::LoadConfig::new(format!("https://localhost:{}", s.grpc.port()));
        (load.tls_ca, load.sessions, load.requests) = (Some(c.pem.clone().into()), 2, Some(2));
        (load.duration, load.progress) = (None, false);
        let report = vla_client::load::run(&load).await.unwrap();
        assert_eq!((report.ok, report.requests), (4, 4), "{:?}", report.errors);
        // Plain-text gRPC to the TLS port fails.
        let plain = ClientConfig::new(format!("http://{}", s.grpc)).retries(0);
        let plain = Client::connect(plain).await.unwrap();
        assert!(plain.metadata().await.is_err());
        // A CA with a plain address is refused rather than ignored.
        let mixed = ClientConfig::new(format!("http://{}", s.grpc)).tls_ca(c.pem.clone());
        assert!(matches!(
            Client::connect(mixed).await.err(),
            Some(ClientError::Connect(e)) if e.contains("https://")
        ));
    });
}

/// Waits until the server closes `sock` (EOF or reset), for at most `within`; the time
/// it took.
fn closed_within(sock: &mut TcpStream, within: Duration) -> Duration {
    let start = Instant::now();
    sock.set_read_timeout(Some(within)).unwrap();
    let mut buf = [0u8; 256];
    loop {
        match sock.read(&mut buf) {
            Ok(0) => return start.elapsed(),
            Ok(_) => continue, // a TLS alert
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                panic!("still open after {within:?}")
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                panic!("still open after {within:?}")
            }
            Err(_) => return start.elapsed(),
        }
    }
}

#[test]
fn a_stalled_handshake_times_out_without_holding_up_other_clients() {
    let c = cert();
    let s = tls_server(&c, &["--header-read-timeout-secs", "1"]);
    // One connection says nothing; another starts a ClientHello and stops.
    let mut silent = TcpStream::connect(s.http).unwrap();
    let mut partial = TcpStream::connect(s.http).unwrap();
    partial
        .write_all(&[0x16, 0x03, 0x01, 0x02, 0x00, 0x01])
        .unwrap();
    // Meanwhile the listener serves others at once.
    let t = Instant::now();
    let base = format!("https://localhost:{}", s.http.port());
    assert_eq!(healthz(&https(&c), &base).unwrap(), "OK\n");
    assert!(
        t.elapsed() < Duration::from_millis(900),
        "{:?}",
        t.elapsed()
    );
    // Both are closed at the header-read timeout, well before the idle timeout (60 s).
    for sock in [&mut silent, &mut partial] {
        let waited = t.elapsed() + closed_within(sock, Duration::from_secs(10));
        assert!(waited >= Duration::from_millis(500), "{waited:?}");
    }
}

#[test]
fn at_the_cap_a_connection_mid_handshake_makes_room() {
    let c = cert();
    let s = tls_server(&c, &["--max-connections", "1"]);
    let mut idle = TcpStream::connect(s.http).unwrap();
    // Accepted and registered before the next one arrives.
    std::thread::sleep(Duration::from_millis(200));
    let base = format!("https://localhost:{}", s.http.port());
    assert_eq!(healthz(&https(&c), &base).unwrap(), "OK\n");
    // Closed to make room, not by the header-read timeout (10 s).
    let waited = closed_within(&mut idle, Duration::from_secs(5));
    assert!(waited < Duration::from_secs(5));
}

/// The binary's stderr up to the line saying where gRPC listens (the warnings come
/// before it), or all of it if it exits first; the child, still running or not.
fn start_binary(args: &[&str]) -> (std::process::Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vla-serve"))
        .args(["serve", "--model", "tiny"])
        .args(args)
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info")
        .env_remove("VLA_API_KEY")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut log = String::new();
    let mut lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
    for line in lines.by_ref().map_while(Result::ok) {
        log.push_str(&line);
        log.push('\n');
        if line.contains("gRPC listening on") {
            break;
        }
    }
    // Keep draining the log so the server never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    (child, log)
}

fn warnings(args: &[&str]) -> Vec<String> {
    let (mut child, log) = start_binary(args);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(log.contains("gRPC listening on"), "{log}");
    log.lines()
        .filter(|l| l.contains("WARN") && l.contains("no API key"))
        .map(str::to_string)
        .collect()
}

#[test]
fn a_listener_open_to_the_network_with_no_key_is_warned_about_once() {
    let open = warnings(&["--http-addr", "0.0.0.0:0", "--grpc-addr", "127.0.0.1:0"]);
    assert_eq!(open.len(), 1, "{open:?}");
    let w = &open[0];
    assert!(w.contains("HTTP listener on 0.0.0.0:"), "{w}");
    assert!(w.contains("--api-key") && w.contains("VLA_API_KEY"), "{w}");
    assert!(
        w.contains("--http-addr 127.0.0.1:") && w.contains("--tls-cert"),
        "{w}"
    );

    let both = warnings(&["--http-addr", "0.0.0.0:0", "--grpc-addr", "0.0.0.0:0"]);
    assert_eq!(both.len(), 2, "{both:?}");
    assert!(both[1].contains("gRPC listener on 0.0.0.0:"), "{}", both[1]);
    assert!(both[1].contains("--grpc-addr 127.0.0.1:"), "{}", both[1]);

    let keyed = [
        "--http-addr",
        "0.0.0.0:0",
        "--grpc-addr",
        "0.0.0.0:0",
        "--api-key",
        "k",
    ];
    assert_eq!(warnings(&keyed), Vec::<String>::new());
    // IPv6's loopback too, where the machine has it.
    let ipv6 = std::net::TcpListener::bind("[::1]:0").is_ok();
    let grpc = if ipv6 { "[::1]:0" } else { "127.0.0.1:0" };
    let local = ["--http-addr", "127.0.0.1:0", "--grpc-addr", grpc];
    assert_eq!(warnings(&local), Vec::<String>::new());
}

#[test]
fn tls_flags_are_refused_at_start_naming_what_is_wrong() {
    let c = cert();
    let (cert, key) = (c.cert.to_str().unwrap(), c.key.to_str().unwrap());
    let refused = |args: &[&str]| {
        let (mut child, log) = start_binary(args);
        let status = child.wait().unwrap();
        assert!(!status.success(), "started with {args:?}:\n{log}");
        assert!(!log.contains("listening on"), "{log}");
        log
    };
    let log = refused(&["--tls-cert", cert]);
    assert!(log.contains("--tls-key"), "{log}");
    let log = refused(&["--tls-key", key]);
    assert!(log.contains("--tls-cert"), "{log}");
    let missing = c.cert.with_file_name("nowhere.pem");
    let log = refused(&["--tls-cert", missing.to_str().unwrap(), "--tls-key", key]);
    assert!(log.contains("nowhere.pem"), "{log}");
    // The certificate file as the key: it holds no key.
    let log = refused(&["--tls-cert", cert, "--tls-key", cert]);
    assert!(log.contains("TLS key") && log.contains("cert.pem"), "{log}");
}
