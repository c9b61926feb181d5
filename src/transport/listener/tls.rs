//! What a listener exposes: TLS from `--tls-cert` / `--tls-key` (rustls on the aws-lc-rs
//! provider), and the warning for an address open to the network with no API key.
//!
//! The handshake runs in the connection's own task, over the [`Guarded`] socket: the
//! accept loop never waits on a client's handshake, the connection holds its slot under
//! the cap (and may be evicted) from the start, and the header-read timeout, which starts
//! at the client's first byte, bounds the handshake too.
//!
//! [`Guarded`]: super::guarded::Guarded

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use rustls::ServerConfig;
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::TlsAcceptor;

/// The TLS flags of `serve`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct TlsArgs {
    /// PEM certificate chain (the server's own first) to serve TLS on both listeners (HTTP
    /// with the openpi websocket, gRPC), HTTP/2 and HTTP/1.1 by ALPN. With `--tls-key`;
    /// without both, the listeners speak plain TCP.
    #[arg(long, env = "VLA_TLS_CERT", value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert` (PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "VLA_TLS_KEY", value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    /// The TLS both listeners serve, or None for plain TCP. Fails, naming the flag or the
    /// file, when one half is missing or a file is unreadable, holds no PEM item of its
    /// kind, or the key is not the certificate's: refused at start, not at the first
    /// client.
    pub fn load(&self) -> anyhow::Result<Option<Tls>> {
        match (&self.tls_cert, &self.tls_key) {
            (None, None) => Ok(None),
            (Some(_), None) => anyhow::bail!("--tls-cert needs --tls-key (VLA_TLS_KEY)"),
            (None, Some(_)) => anyhow::bail!("--tls-key needs --tls-cert (VLA_TLS_CERT)"),
            (Some(cert), Some(key)) => {
                let config = server_config(cert, key)?;
                tracing::info!(cert = %cert.display(), "TLS on both listeners");
                Ok(Some(Tls(TlsAcceptor::from(Arc::new(config)))))
            }
        }
    }
}

/// A listener's TLS: its certificate, key and protocols, shared by its connections.
#[derive(Clone)]
pub struct Tls(pub(super) TlsAcceptor);

impl std::fmt::Debug for Tls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Tls")
    }
}

fn server_config(cert: &Path, key: &Path) -> anyhow::Result<ServerConfig> {
    let chain = CertificateDer::pem_file_iter(cert)
        .and_then(|certs| certs.collect::<Result<Vec<_>, _>>())
        .with_context(|| format!("reading the TLS certificate {}", cert.display()))?;
    if chain.is_empty() {
        anyhow::bail!(
            "the TLS certificate {} holds no PEM CERTIFICATE block",
            cert.display()
        );
    }
    let private = PrivateKeyDer::from_pem_file(key)
        .with_context(|| format!("reading the TLS key {}", key.display()))?;
    // The provider named rather than the process default: a dependency that enables
    // another provider too would otherwise leave the default ambiguous.
    let provider = Arc::new(rustls::crypto::aws_lc_rs::default_provider());
    let mut config = ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?
        .with_no_client_auth()
        .with_single_cert(chain, private)
        .with_context(|| {
            format!(
                "the TLS key {} does not fit the certificate {}",
                key.display(),
                cert.display()
            )
        })?;
    // h2 first: gRPC clients require it; HTTP/1.1 for websockets and plain HTTP clients.
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}

/// Whether a listener on `addr` answers anyone who can reach the machine: bound beyond
/// loopback (0.0.0.0 included) with no API key asked.
pub fn open_to_network(addr: SocketAddr, api_key: bool) -> bool {
    // Canonical: an IPv4-mapped IPv6 address (::ffff:127.0.0.1) is loopback too.
    !api_key && !addr.ip().to_canonical().is_loopback()
}

/// Warns, once for the listener `name` (`HTTP`, `gRPC`) on `addr`, when it is
/// [`open_to_network`]: what that exposes (`serves`) and how to close it.
pub fn warn_if_open(name: &str, addr: SocketAddr, api_key: bool, serves: &str) {
    if open_to_network(addr, api_key) {
        // The listeners' address flags are named after them: --http-addr, --grpc-addr.
        let flag = format!("--{}-addr", name.to_ascii_lowercase());
        let port = addr.port();
        tracing::warn!(
            "the {name} listener on {addr} takes requests from the network with no API \
             key: anyone who reaches it can drive the robot ({serves}). Set --api-key \
             (or VLA_API_KEY), with --tls-cert / --tls-key to keep it off the wire, or \
             bind loopback only ({flag} 127.0.0.1:{port})"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_keyless_non_loopback_address_is_open() {
        let open = |a: &str, key| open_to_network(a.parse().unwrap(), key);
        assert!(open("0.0.0.0:8000", false));
        assert!(open("[::]:8000", false));
        assert!(open("192.168.1.20:50051", false));
        assert!(!open("127.0.0.1:8000", false));
        assert!(!open("127.0.0.2:8000", false));
        assert!(!open("[::1]:8000", false));
        assert!(!open("[::ffff:127.0.0.1]:8000", false));
        assert!(!open("0.0.0.0:8000", true));
        assert!(!open("[::]:8000", true));
    }

    fn args(cert: Option<&Path>, key: Option<&Path>) -> TlsArgs {
        TlsArgs {
            tls_cert: cert.map(Path::to_path_buf),
            tls_key: key.map(Path::to_path_buf),
        }
    }

    fn error(a: &TlsArgs) -> String {
        format!("{:#}", a.load().unwrap_err())
    }

    #[test]
    fn no_flags_is_plain_tcp_and_one_half_is_refused_naming_the_other() {
        assert!(args(None, None).load().unwrap().is_none());
        let p = Path::new("x.pem");
        assert!(error(&args(Some(p), None)).contains("needs --tls-key"));
        assert!(error(&args(None, Some(p))).contains("needs --tls-cert"));
    }

    #[test]
    fn a_bad_file_is_refused_naming_it() {
        let made = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
        let other = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let cert = write("cert.pem", &made.cert.pem());
        let key = write("key.pem", &made.signing_key.serialize_pem());
        let other_key = write("other-key.pem", &other.signing_key.serialize_pem());
        let empty = write("empty.pem", "not PEM\n");
        let missing = dir.path().join("missing.pem");

        assert!(args(Some(&cert), Some(&key)).load().unwrap().is_some());
        let e = error(&args(Some(&missing), Some(&key)));
        assert!(
            e.contains("certificate") && e.contains("missing.pem"),
            "{e}"
        );
        let e = error(&args(Some(&empty), Some(&key)));
        assert!(
            e.contains("no PEM CERTIFICATE") && e.contains("empty.pem"),
            "{e}"
        );
        let e = error(&args(Some(&cert), Some(&empty)));
        assert!(e.contains("TLS key") && e.contains("empty.pem"), "{e}");
        // The certificate's own file as the key: a file with no key in it.
        let e = error(&args(Some(&cert), Some(&cert)));
        assert!(e.contains("TLS key") && e.contains("cert.pem"), "{e}");
        let e = error(&args(Some(&cert), Some(&other_key)));
        assert!(
            e.contains("does not fit") && e.contains("other-key.pem"),
            "{e}"
        );
    }
}
