//! Level 5: `storm serve` (beside `eval`), a trained policy over openpi's websocket policy
//! protocol, the one `openpi_client.websocket_client_policy.WebsocketClientPolicy` speaks
//! (openpi-client 0.1.2 on PyPI):
//!
//! 1. the client opens a websocket (with `Authorization: Api-Key KEY` when the server has a key;
//!    without it, or with another key, the handshake is answered 401);
//! 2. the server sends one binary msgpack message of metadata ([`metadata`]);
//! 3. each binary message from the client is a msgpack map of observations
//!    ([`observation`]), answered by one binary map `{"actions": float32 (n, action_dim),
//!    "server_timing": {"infer_ms": ..}}`: the policy's next chunk ([`Policy::act_chunk`]);
//! 4. a message that cannot be served is answered by a text message saying why (openpi's
//!    client raises it as `RuntimeError`) and the connection stays open; after an error inside
//!    the policy the next message must start an episode (`reset: true`).
//!
//! Each connection is served by one worker thread that owns one policy, loaded by
//! [`load_policy`] as `storm rollout` loads it, so frame history, action queue and slot state
//! are per connection and a slow client holds only its own worker. With every worker busy a new
//! connection is answered 503 at once rather than queued behind a client that may never leave.
//! Nothing is pickled, and the decoder bounds what a message can allocate ([`msgpack`]).

pub mod msgpack;
pub mod observation;

use std::io::Write;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::Device;
use serde_json::json;
use tungstenite::handshake::server::{ErrorResponse, Request as HttpRequest, Response};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::Message;

use crate::policy::export::PolicyInfo;
use crate::policy::rollout::load_policy;
use crate::policy::{Policy, PolicyError};
use msgpack::Writer;
use observation::{parse_request, ObservationSpec};

/// The default message size limit: a stack of 14 frames at 480² is 9.7 MB.
pub const DEFAULT_MAX_MESSAGE: usize = 16 << 20;
/// A connection that has not finished its handshake by then is dropped (it holds a worker).
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// A connection silent for this long is closed, freeing its worker for another client.
const IDLE_TIMEOUT: Duration = Duration::from_secs(600);

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("binding {addr}: {source}")]
    Bind {
        addr: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{0}")]
    Usage(String),
}

#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub policy: PathBuf,
    /// `host:port`; port 0 picks a free one ([`Server::local_addr`] says which).
    pub addr: String,
    pub api_key: Option<String>,
    /// Connections served at once, each with its own loaded policy.
    pub workers: usize,
    /// Largest message accepted, in bytes.
    pub max_message: usize,
}

/// A bound server with its policies loaded; [`Server::run`] serves until the process ends.
pub struct Server {
    listener: TcpListener,
    tx: mpsc::Sender<TcpStream>,
    idle: Arc<AtomicUsize>,
    workers: usize,
}

/// Per-connection settings every worker shares.
struct Shared {
    api_key: Option<String>,
    max_message: usize,
    spec: ObservationSpec,
    action_dim: usize,
    metadata: Vec<u8>,
}

impl Server {
    /// Load `workers` copies of the policy (each on the thread that will use it) and bind.
    pub fn bind(opts: &ServeOptions, device: &Device) -> Result<Self, ServeError> {
        if opts.workers == 0 {
            return Err(ServeError::Usage("--workers must be at least 1".into()));
        }
        if opts.max_message < 1024 {
            return Err(ServeError::Usage(format!(
                "a message limit of {} bytes cannot hold an observation",
                opts.max_message
            )));
        }
        let info = PolicyInfo::read(&opts.policy)?;
        let shared = Arc::new(Shared {
            api_key: opts.api_key.clone(),
            max_message: opts.max_message,
            spec: ObservationSpec::of(&info),
            action_dim: info.action_dim,
            metadata: metadata(&opts.policy, &info, opts.max_message)?,
        });
        let listener = TcpListener::bind(&opts.addr).map_err(|source| ServeError::Bind {
            addr: opts.addr.clone(),
            source,
        })?;
        let (tx, rx) = mpsc::channel::<TcpStream>();
        let rx = Arc::new(Mutex::new(rx));
        let idle = Arc::new(AtomicUsize::new(0));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), PolicyError>>();
        for w in 0..opts.workers {
            let (rx, idle, shared, ready) =
                (rx.clone(), idle.clone(), shared.clone(), ready_tx.clone());
            let (dir, env, task, device) = (
                opts.policy.clone(),
                info.env.clone(),
                info.tasks.first().cloned().unwrap_or_default(),
                device.clone(),
            );
            std::thread::Builder::new()
                .name(format!("serve-{w}"))
                .spawn(move || {
                    let spec = dir.to_string_lossy().into_owned();
                    let mut policy =
                        match load_policy(&spec, &env, &task, shared.action_dim, &device) {
                            Ok(p) => p,
                            Err(e) => {
                                let _ = ready.send(Err(e));
                                return;
                            }
                        };
                    // Idle before ready: once every worker is ready, accept may hand out all
                    // of them (the other order refused a client now and then with 503).
                    idle.fetch_add(1, Ordering::SeqCst);
                    let _ = ready.send(Ok(()));
                    loop {
                        let stream = match rx.lock().expect("worker queue").recv() {
                            Ok(s) => s,
                            Err(_) => return,
                        };
                        let peer = stream
                            .peer_addr()
                            .map_or("?".to_string(), |a| a.to_string());
                        if let Err(e) = serve_connection(stream, policy.as_mut(), &shared) {
                            eprintln!("storm serve: {peer}: {e}");
                        }
                        idle.fetch_add(1, Ordering::SeqCst);
                    }
                })
                .map_err(|e| ServeError::Usage(format!("starting a worker thread: {e}")))?;
        }
        drop(ready_tx);
        for _ in 0..opts.workers {
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(e.into()),
                Err(_) => return Err(ServeError::Usage("a worker thread died loading".into())),
            }
        }
        Ok(Self {
            listener,
            tx,
            idle,
            workers: opts.workers,
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Accept connections forever, each handed to an idle worker.
    pub fn run(self) -> Result<(), ServeError> {
        for stream in self.listener.incoming() {
            let stream = match stream {
                Ok(s) => s,
                // A connection that failed before accept (reset, fd limit): the others go on.
                Err(e) => {
                    eprintln!("storm serve: accept: {e}");
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
            };
            let took = self
                .idle
                .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
                .is_ok();
            if took {
                if self.tx.send(stream).is_err() {
                    return Err(ServeError::Usage("every worker thread has ended".into()));
                }
            } else {
                refuse_busy(stream, self.workers);
            }
        }
        Ok(())
    }
}

/// HTTP 503 before any handshake: the client's `connect` fails with the reason.
fn refuse_busy(mut stream: TcpStream, workers: usize) {
    let body = format!("storm serve: all {workers} workers are serving clients; retry later\n");
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    let _ = write!(
        stream,
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
}

/// The metadata message: what the policy needs and returns, for a client to check before it
/// sends anything.
pub fn metadata(dir: &Path, info: &PolicyInfo, max_message: usize) -> Result<Vec<u8>, PolicyError> {
    let spec = ObservationSpec::of(info);
    let mut keys = serde_json::Map::new();
    if let (Some((cam, h, w)), Some(key)) = (&spec.camera, spec.image_key()) {
        keys.insert(
            key,
            json!(format!("uint8 ({h}, {w}, 3) RGB from camera `{cam}` (other sizes are resized), or (T, {h}, {w}, 3): the T frames since the previous message")),
        );
    }
    keys.insert(
        observation::STATE.into(),
        json!(format!(
            "({},) proprioception, or (T, {})",
            spec.proprio_dim, spec.proprio_dim
        )),
    );
    if spec.environment_state {
        keys.insert(
            observation::ENVIRONMENT_STATE.into(),
            json!("(S,) the simulator's state vector (MetaWorld's 39-d observation), or (T, S)"),
        );
    }
    keys.insert(
        observation::PROMPT.into(),
        json!("the instruction (str), required with reset"),
    );
    keys.insert(
        observation::RESET.into(),
        json!("true on an episode's first message"),
    );
    keys.insert(
        observation::SEED.into(),
        json!("the episode's seed (int, default 0)"),
    );
    let m = json!({
        "server": "storm",
        "version": env!("CARGO_PKG_VERSION"),
        "policy": info.policy.visual.to_string(),
        "fingerprint": PolicyInfo::fingerprint(dir)?,
        "env": info.env,
        "tasks": info.tasks,
        "instructions": info.instructions,
        "camera": spec.camera.as_ref().map(|(c, _, _)| c.clone()),
        "image_hw": spec.camera.as_ref().map(|(_, h, w)| [*h, *w]),
        "proprio_dim": spec.proprio_dim,
        "action_dim": info.action_dim,
        "history": info.policy.history,
        "n_action_steps": if info.policy.temporal_ensemble.is_some() { 1 } else { info.policy.n_action_steps },
        "max_frames_per_message": spec.max_frames,
        "max_message_bytes": max_message,
        "observation_keys": keys,
        "reply": "actions: float32 (n_action_steps, action_dim), the actions to execute before the next message; server_timing: {infer_ms}",
    });
    let mut w = Writer::new();
    w.json(&m);
    Ok(w.buf)
}

#[derive(Debug, thiserror::Error)]
enum ConnError {
    #[error("handshake: {0}")]
    Handshake(String),
    #[error(transparent)]
    Ws(#[from] tungstenite::Error),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Constant-time comparison: the time to reject a key says nothing about how much of it matched.
fn same_key(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn serve_connection(
    stream: TcpStream,
    policy: &mut dyn Policy,
    shared: &Shared,
) -> Result<(), ConnError> {
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT))?;
    stream.set_write_timeout(Some(HANDSHAKE_TIMEOUT))?;
    let key = shared.api_key.as_ref().map(|k| format!("Api-Key {k}"));
    let check = |req: &HttpRequest, resp: Response| -> Result<Response, ErrorResponse> {
        if let Some(k) = &key {
            let got = req
                .headers()
                .get("authorization")
                .map(|v| v.as_bytes())
                .unwrap_or_default();
            if !same_key(got, k.as_bytes()) {
                let mut r = ErrorResponse::new(Some(
                    "storm serve: missing or wrong Authorization: Api-Key header\n".into(),
                ));
                *r.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
                return Err(r);
            }
        }
        Ok(resp)
    };
    let config = WebSocketConfig::default()
        .max_message_size(Some(shared.max_message))
        .max_frame_size(Some(shared.max_message));
    let mut ws = tungstenite::accept_hdr_with_config(stream, check, Some(config))
        .map_err(|e| ConnError::Handshake(e.to_string()))?;
    ws.get_ref().set_read_timeout(Some(IDLE_TIMEOUT))?;
    ws.get_ref().set_write_timeout(Some(IDLE_TIMEOUT))?;
    ws.send(Message::binary(shared.metadata.clone()))?;
    let mut session = Session { instruction: None };
    loop {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(())
            }
            Err(tungstenite::Error::Capacity(e)) => {
                // The rest of the oversized message is unread: the stream cannot be resynced.
                let _ = ws.send(Message::text(format!(
                    "storm serve: {e} (the limit is {} bytes); closing",
                    shared.max_message
                )));
                let _ = ws.close(Some(CloseFrame {
                    code: CloseCode::Size,
                    reason: "message too big".into(),
                }));
                let _ = ws.flush();
                linger(ws.get_mut(), shared.max_message);
                return Ok(());
            }
            Err(e) => return Err(e.into()),
        };
        let reply = match msg {
            Message::Binary(b) => match session.handle(&b, policy, shared) {
                Ok(r) => Message::binary(r),
                Err(e) => Message::text(format!("storm serve: {e}")),
            },
            Message::Text(_) => Message::text(
                "storm serve: expected a binary msgpack message of observations, got text",
            ),
            Message::Close(_) => {
                // tungstenite answers the close on the next read, which then ends the loop.
                continue;
            }
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
        };
        ws.send(reply)?;
    }
}

/// Read and drop what the client is still sending (for a second at most, a few messages' worth)
/// before closing: closing a socket with unread data resets it, and the client would lose the
/// error message in flight.
fn linger(stream: &mut TcpStream, limit: usize) {
    use std::io::Read;
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let t0 = Instant::now();
    let mut buf = vec![0u8; 64 << 10];
    let mut total = 0;
    while t0.elapsed() < Duration::from_secs(1) && total < 4 * limit {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => total += n,
        }
    }
}

/// One connection's episode: its instruction once `reset` started one.
struct Session {
    instruction: Option<String>,
}

impl Session {
    fn handle(
        &mut self,
        msg: &[u8],
        policy: &mut dyn Policy,
        shared: &Shared,
    ) -> Result<Vec<u8>, String> {
        let req = parse_request(msg, &shared.spec, self.instruction.as_deref())
            .map_err(|e| e.to_string())?;
        // `infer_ms` is the policy's time alone, as in-process `act` would spend it: a client's
        // round trip minus it is what serving costs.
        let t0 = Instant::now();
        if req.reset {
            let prompt = req
                .prompt
                .clone()
                .ok_or("`reset` starts an episode: send its instruction as `prompt`")?;
            self.instruction = None;
            policy.reset(&prompt, req.seed).map_err(|e| e.to_string())?;
            self.instruction = Some(prompt);
        } else {
            match (&self.instruction, &req.prompt) {
                (None, _) => {
                    return Err(
                        "no episode: send `reset: true` (with `prompt`) to start one".into(),
                    )
                }
                (Some(i), Some(p)) if i != p => {
                    return Err(format!(
                        "`prompt` {p:?} is not this episode's {i:?}: send `reset: true` to start a new episode"
                    ))
                }
                _ => {}
            }
        }
        let chunk = match policy.act_chunk(&req.frames) {
            Ok(c) => c,
            Err(e) => {
                // The history may hold part of this message: the episode cannot go on.
                self.instruction = None;
                return Err(format!("{e} (send `reset: true` to start again)"));
            }
        };
        let infer_ms = t0.elapsed().as_secs_f64() * 1e3;
        let a = shared.action_dim;
        if let Some(bad) = chunk.iter().find(|row| row.len() != a) {
            self.instruction = None;
            return Err(format!(
                "the policy returned a {}-d action, its action_dim is {a}",
                bad.len()
            ));
        }
        let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
        let mut w = Writer::new();
        w.map_len(2);
        w.str("actions");
        w.ndarray_f32(&[chunk.len(), a], &flat);
        w.str("server_timing");
        w.map_len(1);
        w.str("infer_ms");
        w.f64(infer_ms);
        Ok(w.buf)
    }
}
