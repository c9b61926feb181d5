//! The async gRPC client: metadata, sessions, Act, and a control loop over `StreamAct`.

use std::sync::Arc;
use std::time::Duration;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use crate::pb::{self, policy_service_client::PolicyServiceClient};
use crate::{ClientError, Observation};

pub type Metadata = pb::Metadata;
pub type Timings = pb::StageTimings;

/// Where and how to reach the server.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// `http://HOST:PORT` of the gRPC port; `https://HOST:PORT` for a server started with
    /// `--tls-cert` (its name must be in the certificate).
    pub endpoint: String,
    /// Sent as `authorization: Bearer KEY`.
    pub api_key: Option<String>,
    /// PEM certificates an `https://` server's certificate must chain to (a self-signed
    /// server's own certificate, a private CA); none: the system's roots.
    pub tls_ca: Option<Vec<u8>>,
    pub connect_timeout: Duration,
    /// Per-call deadline (sent as `grpc-timeout`); none by default.
    pub timeout: Option<Duration>,
    /// Retries of a call whose connection failed, with exponential backoff.
    pub retries: u32,
    pub backoff: Duration,
    pub max_backoff: Duration,
}

impl ClientConfig {
    pub fn new(endpoint: impl Into<String>) -> ClientConfig {
        ClientConfig {
            endpoint: endpoint.into(),
            api_key: None,
            tls_ca: None,
            connect_timeout: Duration::from_secs(5),
            timeout: None,
            retries: 5,
            backoff: Duration::from_millis(50),
            max_backoff: Duration::from_secs(2),
        }
    }

    pub fn api_key(mut self, key: impl Into<String>) -> ClientConfig {
        self.api_key = Some(key.into());
        self
    }

    /// Trusts the PEM certificates `pem` for an `https://` endpoint (the `tls_ca` field).
    pub fn tls_ca(mut self, pem: impl Into<Vec<u8>>) -> ClientConfig {
        self.tls_ca = Some(pem.into());
        self
    }

    pub fn timeout(mut self, timeout: Duration) -> ClientConfig {
        self.timeout = Some(timeout);
        self
    }

    pub fn retries(mut self, retries: u32) -> ClientConfig {
        self.retries = retries;
        self
    }
}

/// Exponential backoff between retries of a call whose connection failed, with jitter:
/// each wait is drawn uniformly from the upper half of the current delay, so clients that
/// lost the same replica at the same moment do not all come back at the same moment.
struct Backoff {
    delay: Duration,
    max: Duration,
    attempts_left: u32,
}

impl Backoff {
    fn new(cfg: &ClientConfig) -> Backoff {
        Backoff {
            delay: cfg.backoff,
            max: cfg.max_backoff,
            attempts_left: cfg.retries,
        }
    }

    /// The next wait, in [delay / 2, delay]; the delay then doubles up to the maximum.
    fn next_wait(&mut self, rng: &mut impl rand::Rng) -> Duration {
        let wait = self.delay.mul_f64(rng.random_range(0.5..=1.0));
        self.delay = (self.delay * 2).min(self.max);
        wait
    }

    /// Sleeps and returns true when `err` is worth another try and retries remain.
    async fn wait_before_retry(&mut self, err: &ClientError) -> bool {
        if !err.is_transient() || self.attempts_left == 0 {
            return false;
        }
        tracing::debug!(error = %err, attempts_left = self.attempts_left, "retrying");
        let wait = self.next_wait(&mut rand::rng());
        tokio::time::sleep(wait).await;
        self.attempts_left -= 1;
        true
    }
}

/// One Act's answer.
#[derive(Debug, Clone)]
pub struct ActResult {
    pub session_id: String,
    /// 0 for a session's first (cold) chunk.
    pub chunk_index: u64,
    pub horizon: usize,
    pub action_dim: usize,
    /// Row-major `[horizon, action_dim]`.
    pub actions: Vec<f32>,
    pub timings: Timings,
    pub reuse: pb::ReuseFacts,
    pub prompt_truncated: bool,
    /// What real-time chunking did, when the request asked for it.
    pub rtc: Option<pb::RtcFacts>,
    /// The batch the request ran in on the server (size 1: alone).
    pub batch: pb::BatchFacts,
}

impl ActResult {
    /// The action for step `t` of the chunk.
    pub fn action(&self, t: usize) -> &[f32] {
        &self.actions[t * self.action_dim..(t + 1) * self.action_dim]
    }

    /// Whether the server reused the session's cached vision tokens for this chunk.
    pub fn is_reuse(&self) -> bool {
        self.reuse.kind() == pb::ChunkKind::Reuse
    }
}

impl TryFrom<pb::ActResponse> for ActResult {
    type Error = ClientError;
    fn try_from(r: pb::ActResponse) -> Result<ActResult, ClientError> {
        let (h, d) = (r.horizon as usize, r.action_dim as usize);
        if r.actions.len() != h * d * 4 {
            return Err(ClientError::Protocol(format!(
                "{} action bytes for a [{h}, {d}] f32 chunk",
                r.actions.len()
            )));
        }
        let actions = r
            .actions
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        Ok(ActResult {
            session_id: r.session_id,
            chunk_index: r.chunk_index,
            horizon: h,
            action_dim: d,
            actions,
            timings: r.timings.unwrap_or_default(),
            reuse: r.reuse.unwrap_or_default(),
            prompt_truncated: r.prompt_truncated,
            rtc: r.rtc,
            batch: r.batch.unwrap_or_default(),
        })
    }
}

/// A cheap-to-clone handle; clones share one HTTP/2 connection.
#[derive(Clone)]
pub struct Client {
    grpc: PolicyServiceClient<Channel>,
    cfg: Arc<ClientConfig>,
}

impl Client {
    /// Connects on first use and reconnects by itself after the connection breaks.
    pub async fn connect(cfg: ClientConfig) -> Result<Client, ClientError> {
        let bad =
            |e: &dyn std::fmt::Display| ClientError::Connect(format!("`{}`: {e}", cfg.endpoint));
        let mut endpoint = Endpoint::from_shared(cfg.endpoint.clone())
            .map_err(|e| bad(&e))?
            .connect_timeout(cfg.connect_timeout)
            .tcp_nodelay(true);
        // tonic speaks TLS to `https://` alone: a CA given for a plain address would be
        // ignored, so it is refused instead.
        if endpoint.uri().scheme_str() == Some("https") {
            let tls = match &cfg.tls_ca {
                Some(pem) => ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)),
                None => ClientTlsConfig::new().with_native_roots(),
            };
            endpoint = endpoint.tls_config(tls).map_err(|e| bad(&e))?;
        } else if cfg.tls_ca.is_some() {
            return Err(bad(&"a TLS CA is given: the address must be https://"));
        }
        Ok(Client {
            grpc: PolicyServiceClient::new(endpoint.connect_lazy()),
            cfg: Arc::new(cfg),
        })
    }

    pub fn config(&self) -> &ClientConfig {
        &self.cfg
    }

    /// `msg` with the API key, the session id (for proxies that route by
    /// `x-session-id`) and the deadline.
    fn request<T>(&self, msg: T, session: Option<&str>) -> tonic::Request<T> {
        let mut req = tonic::Request::new(msg);
        let md = req.metadata_mut();
        if let Some(key) = &self.cfg.api_key {
            if let Ok(v) = format!("Bearer {key}").parse() {
                md.insert("authorization", v);
            }
        }
        if let Some(v) = session
            .filter(|s| !s.is_empty())
            .and_then(|s| s.parse().ok())
        {
            md.insert("x-session-id", v);
        }
        if let Some(t) = self.cfg.timeout {
            req.set_timeout(t);
        }
        req
    }

    /// Runs `call` again while the connection fails, backing off exponentially.
    async fn retrying<T, F, Fut>(&self, mut call: F) -> Result<T, ClientError>
    where
        F: FnMut(PolicyServiceClient<Channel>) -> Fut,
        Fut: std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let mut backoff = Backoff::new(&self.cfg);
        loop {
            match call(self.grpc.clone()).await {
                Ok(r) => return Ok(r.into_inner()),
                Err(status) => {
                    let err = ClientError::from(status);
                    if !backoff.wait_before_retry(&err).await {
                        return Err(err);
                    }
                }
            }
        }
    }

    pub async fn metadata(&self) -> Result<Metadata, ClientError> {
        self.retrying(|mut c| {
            let req = self.request(pb::GetMetadataRequest {}, None);
            async move { c.get_metadata(req).await }
        })
        .await
    }

    pub async fn open_session(&self) -> Result<String, ClientError> {
        let r = self
            .retrying(|mut c| {
                let req = self.request(pb::OpenSessionRequest {}, None);
                async move { c.open_session(req).await }
            })
            .await?;
        Ok(r.session_id)
    }

    pub async fn close_session(&self, session_id: &str) -> Result<(), ClientError> {
        self.retrying(|mut c| {
            let msg = pb::CloseSessionRequest {
                session_id: session_id.to_string(),
            };
            let req = self.request(msg, Some(session_id));
            async move { c.close_session(req).await }
        })
        .await?;
        Ok(())
    }

    /// One Act on `session_id` (opened cold by the server if it does not know it).
    pub async fn act(&self, session_id: &str, obs: &Observation) -> Result<ActResult, ClientError> {
        let r = self
            .retrying(|mut c| {
                let req = self.request(obs.request(session_id), Some(session_id));
                async move { c.act(req).await }
            })
            .await?;
        ActResult::try_from(r)
    }

    /// A session handle: `id`, or a new session opened on the server.
    pub async fn session(&self, id: Option<String>) -> Result<Session, ClientError> {
        let id = match id {
            Some(id) => id,
            None => self.open_session().await?,
        };
        Ok(Session {
            client: self.clone(),
            id,
        })
    }

    /// A lock-step control loop on one `StreamAct` stream. With no id, the server opens
    /// a session on the first step.
    pub async fn control_loop(&self, session_id: Option<&str>) -> Result<ControlLoop, ClientError> {
        let mut lp = ControlLoop {
            client: self.clone(),
            session_id: session_id.map(str::to_string),
            stream: None,
        };
        lp.open().await?;
        Ok(lp)
    }
}

/// A session on the server, used by one control loop.
#[derive(Clone)]
pub struct Session {
    client: Client,
    id: String,
}

impl Session {
    pub fn id(&self) -> &str {
        &self.id
    }

    pub async fn act(&mut self, obs: &Observation) -> Result<ActResult, ClientError> {
        self.client.act(&self.id, obs).await
    }

    /// Frees the session's cache on the server now rather than at its idle timeout.
    pub async fn close(self) -> Result<(), ClientError> {
        self.client.close_session(&self.id).await
    }
}

struct Stream {
    tx: tokio::sync::mpsc::Sender<pb::ActRequest>,
    rx: tonic::Streaming<pb::ActResponse>,
}

/// One robot's control loop over `StreamAct`: each [`ControlLoop::step`] sends one
/// observation and waits for its chunk. A broken stream is reopened on the same session.
pub struct ControlLoop {
    client: Client,
    session_id: Option<String>,
    stream: Option<Stream>,
}

impl ControlLoop {
    async fn open(&mut self) -> Result<(), ClientError> {
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let outbound = tokio_stream::wrappers::ReceiverStream::new(rx);
        let req = self.client.request(outbound, self.session_id.as_deref());
        let rx = self.client.grpc.clone().stream_act(req).await?.into_inner();
        self.stream = Some(Stream { tx, rx });
        Ok(())
    }

    /// The session id, once the server has assigned or confirmed it.
    pub fn session_id(&self) -> Option<&str> {
        self.session_id.as_deref()
    }

    async fn try_step(&mut self, obs: &Observation) -> Result<ActResult, ClientError> {
        if self.stream.is_none() {
            self.open().await?;
        }
        let s = self.stream.as_mut().expect("opened above");
        let req = obs.request(self.session_id.as_deref().unwrap_or(""));
        if s.tx.send(req).await.is_err() {
            self.stream = None;
            return Err(ClientError::Unavailable("the stream closed".into()));
        }
        let answer = s.rx.message().await;
        let r = match answer {
            Ok(Some(r)) => ActResult::try_from(r)?,
            Ok(None) => {
                self.stream = None;
                return Err(ClientError::Unavailable(
                    "the server ended the stream".into(),
                ));
            }
            Err(status) => {
                self.stream = None; // an error status always ends the stream
                return Err(status.into());
            }
        };
        self.session_id.get_or_insert_with(|| r.session_id.clone());
        Ok(r)
    }

    pub async fn step(&mut self, obs: &Observation) -> Result<ActResult, ClientError> {
        let mut backoff = Backoff::new(&self.client.cfg);
        loop {
            match self.try_step(obs).await {
                Err(e) if backoff.wait_before_retry(&e).await => {}
                other => return other,
            }
        }
    }
}

#[cfg(test)]
mod backoff_tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn waits_double_to_the_cap_and_are_jittered() {
        let mut b = Backoff::new(&ClientConfig {
            backoff: Duration::from_millis(100),
            max_backoff: Duration::from_millis(800),
            ..ClientConfig::new("http://x")
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let waits: Vec<Duration> = (0..6).map(|_| b.next_wait(&mut rng)).collect();
        for (w, delay) in waits.iter().zip([100u64, 200, 400, 800, 800, 800]) {
            let delay = Duration::from_millis(delay);
            assert!(
                *w >= delay / 2 && *w <= delay,
                "{w:?} outside [{:?}, {delay:?}]",
                delay / 2
            );
        }
        // Two clients that failed together wait different times.
        let mut a = Backoff::new(&ClientConfig::new("http://x"));
        let mut c = Backoff::new(&ClientConfig::new("http://x"));
        let mut rng_a = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut rng_c = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        assert_ne!(a.next_wait(&mut rng_a), c.next_wait(&mut rng_c));
    }
}
