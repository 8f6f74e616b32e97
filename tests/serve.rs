//! `storm serve` end to end: the real binary, real MetaWorld episodes, tiny policies trained on
//! the random-weight fixture backbones.
//!
//! The reference is the in-process policy: each episode is played here through the library
//! (`play_episode`, as `storm rollout` plays it), recording every observation and action. The
//! same observations then go to the server, one message per chunk carrying the frames since the
//! previous message, and the served actions must equal the in-process ones exactly: the policy
//! saw the same frames in the same order, so the closed loop through the server would have
//! played the same episode. openpi's own client (openpi-client 0.1.2 from PyPI, in the venv of
//! scripts/setup-serve.sh, ./.venv-serve or $STORM_SERVE_VENV) sends them in the first test;
//! with STORM_REQUIRE_SERVE set a missing venv fails it instead of skipping. The hostile-input,
//! api-key and concurrency tests use tungstenite's client and need no venv.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use common::{storm, tmp_dir};
use storm::envs::{python, EpisodeSpec, Observation, Shift};
use storm::eval::rollout::{play_episode, EpisodeOptions};
use storm::eval::sim::SimSettings;
use storm::policy::rollout::LearnedPolicy;
use storm::policy::{Policy, PolicyError};
use storm::serve::msgpack::{decode, NdArray, Value, Writer};
use tungstenite::{Message, WebSocket};

const TASK: &str = "drawer-open-v3";
/// Two chunks of 10 and a part of one: the history crosses chunk boundaries.
const HORIZON: usize = 25;
const SEEDS: [u64; 2] = [100_000, 100_001];

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(args: &[&str]) -> String {
    let (ok, out, err) = storm(args);
    assert!(ok, "storm {}: {err}", args.join(" "));
    out
}

/// Three demonstrations at the fixture module's input size.
fn demos() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let d = tmp_dir("serve-demos");
        std::fs::remove_dir_all(&d).unwrap();
        run(&[
            "collect",
            "--tasks",
            TASK,
            "--episodes",
            "3",
            "--size",
            "112",
            "--out",
            d.to_str().unwrap(),
        ]);
        d
    })
}

/// A policy of `visual` trained a few steps (configs/policy-cpu.toml: history 4, chunks of 10).
fn trained(visual: &str) -> PathBuf {
    let out = tmp_dir(&format!("serve-policy-{visual}"));
    std::env::set_current_dir(repo()).unwrap();
    run(&[
        "--threads",
        "1",
        "train-policy",
        "--config",
        repo().join("configs/policy-cpu.toml").to_str().unwrap(),
        "--demos",
        demos().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--visual",
        visual,
        "--steps",
        "4",
        "--quiet",
    ]);
    out
}

/// A slot policy (images, nouns, seeded slot noise) and a state policy.
fn slots_policy() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| trained("slots-scratch"))
}

fn state_policy() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| trained("state"))
}

/// One episode as the in-process policy played it.
#[derive(Clone)]
struct Episode {
    prompt: String,
    seed: u64,
    camera: String,
    frames: Vec<Observation>,
    actions: Vec<Vec<f32>>,
}

/// The policy of the episode loop, recording what it saw and did.
struct Recorder<'a> {
    inner: &'a mut LearnedPolicy,
    frames: Vec<Observation>,
    actions: Vec<Vec<f32>>,
    prompt: String,
}

impl Policy for Recorder<'_> {
    fn name(&self) -> String {
        self.inner.name()
    }
    fn reset(&mut self, instruction: &str, seed: u64) -> Result<(), PolicyError> {
        self.prompt = instruction.to_string();
        self.inner.reset(instruction, seed)
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<f32>, PolicyError> {
        let a = self.inner.act(obs)?;
        self.frames.push(obs.clone());
        self.actions.push(a.clone());
        Ok(a)
    }
}

/// The in-process episodes of `policy` on [`SEEDS`].
fn play_in_process(policy: &Path) -> Vec<Episode> {
    let mut p = LearnedPolicy::load(policy, &candle_core::Device::Cpu).unwrap();
    let camera = p.info().camera.clone();
    let size = p.info().frame_hw.0;
    python::start(None).expect("venv from scripts/setup-python.sh");
    let settings = SimSettings::resolve(
        "metaworld",
        None,
        Some(std::slice::from_ref(&camera)),
        Some(size),
        None,
        Some(HORIZON),
    )
    .unwrap();
    let mut sim = settings.build(TASK).unwrap();
    SEEDS
        .iter()
        .map(|&seed| {
            let mut rec = Recorder {
                inner: &mut p,
                frames: Vec::new(),
                actions: Vec::new(),
                prompt: String::new(),
            };
            let spec = EpisodeSpec {
                seed,
                shift: Shift::None,
            };
            let o = play_episode(
                sim.env(),
                &mut rec,
                &spec,
                &EpisodeOptions::default(),
                |_| {},
            )
            .unwrap();
            assert_eq!(o.steps, HORIZON);
            Episode {
                prompt: rec.prompt,
                seed,
                camera: camera.clone(),
                frames: rec.frames,
                actions: rec.actions,
            }
        })
        .collect()
}

fn slots_episodes() -> &'static [Episode] {
    static E: OnceLock<Vec<Episode>> = OnceLock::new();
    E.get_or_init(|| play_in_process(slots_policy()))
}

/// A running `storm serve`, killed on drop; its stderr is kept for failure messages.
struct Server {
    child: Child,
    port: u16,
    log: Arc<Mutex<String>>,
}

impl Server {
    fn start(policy: &Path, extra: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_storm"))
            .args(["--threads", "1", "serve", "--policy"])
            .arg(policy)
            .args(["--port", "0"])
            .args(extra)
            .stderr(Stdio::piped())
            .spawn()
            .expect("storm serve starts");
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let mut seen = String::new();
        let port = loop {
            let line = lines
                .next()
                .unwrap_or_else(|| panic!("storm serve ended before listening:\n{seen}"))
                .unwrap();
            seen.push_str(&line);
            seen.push('\n');
            if let Some(rest) = line.split("ws://").nth(1) {
                let addr = rest.split_whitespace().next().unwrap();
                assert!(
                    addr.starts_with("127.0.0.1:"),
                    "loopback by default: {line}"
                );
                break addr.rsplit(':').next().unwrap().parse().unwrap();
            }
        };
        let log = Arc::new(Mutex::new(seen));
        let l = log.clone();
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                l.lock().unwrap().push_str(&(line + "\n"));
            }
        });
        Self { child, port, log }
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    fn assert_running(&mut self) {
        assert!(
            self.child.try_wait().unwrap().is_none(),
            "the server died:\n{}",
            self.log()
        );
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

type Ws = WebSocket<TcpStream>;

/// A websocket client; `Err` is the handshake's HTTP status (or the error text).
fn connect(port: u16, api_key: Option<&str>) -> Result<(Ws, Value<'static>), String> {
    use tungstenite::client::IntoClientRequest;
    let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(120)))
        .unwrap();
    let mut req = format!("ws://127.0.0.1:{port}/")
        .into_client_request()
        .unwrap();
    if let Some(k) = api_key {
        req.headers_mut()
            .insert("authorization", format!("Api-Key {k}").parse().unwrap());
    }
    let (mut ws, _) = tungstenite::client(req, stream).map_err(|e| match e {
        tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r)) => {
            r.status().as_u16().to_string()
        }
        other => other.to_string(),
    })?;
    let meta = match ws.read().unwrap() {
        Message::Binary(b) => {
            let owned: &'static [u8] = Box::leak(b.to_vec().into_boxed_slice());
            decode(owned).unwrap()
        }
        other => panic!("metadata is binary msgpack, got {other:?}"),
    };
    Ok((ws, meta))
}

/// The observation message of `frames` (the frames since the previous message).
fn message(ep: &Episode, frames: &[Observation], reset: bool) -> Vec<u8> {
    let t = frames.len();
    let mut w = Writer::new();
    w.map_len(if reset { 6 } else { 4 });
    let img = &frames[0].frame.images[0];
    let pixels: Vec<u8> = frames
        .iter()
        .flat_map(|f| f.frame.images[0].rgb.clone())
        .collect();
    w.str(&format!("observation/images/{}", ep.camera));
    w.ndarray(&[t, img.height, img.width, 3], "|u1", &pixels);
    let p = frames[0].frame.proprio.len();
    let proprio: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.frame.proprio.clone())
        .collect();
    w.str("observation/state");
    w.ndarray_f32(&[t, p], &proprio);
    let s = frames[0].frame.state.len();
    let state: Vec<u8> = frames
        .iter()
        .flat_map(|f| f.frame.state.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    w.str("observation/environment_state");
    w.ndarray(&[t, s], "<f8", &state);
    w.str("prompt");
    w.str(&ep.prompt);
    if reset {
        w.str("reset");
        w.bool(true);
        w.str("seed");
        w.uint(ep.seed);
    }
    w.buf
}

/// The actions `(n, A)` of a reply, or the server's error text.
fn reply(ws: &mut Ws) -> Result<Vec<Vec<f32>>, String> {
    match ws.read().unwrap() {
        Message::Binary(b) => {
            let v = decode(&b).unwrap();
            assert!(v
                .get("server_timing")
                .and_then(|t| t.get("infer_ms"))
                .is_some());
            let a = NdArray::from_value(v.get("actions").expect("actions"))
                .unwrap()
                .unwrap();
            assert_eq!(a.shape.len(), 2);
            let x = a.to_f64();
            Ok(x.chunks(a.shape[1])
                .map(|r| r.iter().map(|&v| v as f32).collect())
                .collect())
        }
        Message::Text(t) => Err(t.to_string()),
        other => panic!("unexpected {other:?}"),
    }
}

/// Plays an episode through one connection, a message at a time.
struct Replay<'a> {
    ep: &'a Episode,
    last: Option<usize>,
    t: usize,
    served: Vec<Vec<f32>>,
}

impl<'a> Replay<'a> {
    fn new(ep: &'a Episode) -> Self {
        Self {
            ep,
            last: None,
            t: 0,
            served: Vec::new(),
        }
    }
    fn done(&self) -> bool {
        self.t >= self.ep.frames.len()
    }
    fn step(&mut self, ws: &mut Ws) {
        let from = self.last.map_or(0, |l| l + 1);
        let msg = message(self.ep, &self.ep.frames[from..=self.t], self.last.is_none());
        ws.send(Message::binary(msg)).unwrap();
        let chunk = reply(ws).unwrap_or_else(|e| panic!("step {}: {e}", self.t));
        assert!(!chunk.is_empty());
        self.last = Some(self.t);
        self.t += chunk.len();
        self.served.extend(chunk);
    }
    fn check(&self) {
        assert_eq!(
            &self.served[..self.ep.actions.len()],
            &self.ep.actions[..],
            "served actions differ from the in-process ones (seed {})",
            self.ep.seed
        );
    }
}

/// ./.venv-serve (or $STORM_SERVE_VENV), or `None` to skip.
fn serve_venv() -> Option<PathBuf> {
    let v = std::env::var_os("STORM_SERVE_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv-serve"));
    if v.join("bin/python").is_file() {
        return Some(v);
    }
    if std::env::var_os("STORM_REQUIRE_SERVE").is_some() {
        panic!(
            "STORM_REQUIRE_SERVE is set but {} is missing: run scripts/setup-serve.sh",
            v.display()
        );
    }
    eprintln!(
        "skipping: no {} (scripts/setup-serve.sh makes it)",
        v.display()
    );
    None
}

/// Raw little-endian files of an episode for the Python client.
fn write_episode(ep: &Episode, dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let f0 = &ep.frames[0].frame;
    let (h, w) = f0.images.first().map_or((0, 0), |i| (i.height, i.width));
    let meta = serde_json::json!({
        "steps": ep.frames.len(),
        "image_hw": [h, w],
        "proprio_dim": f0.proprio.len(),
        "prompt": ep.prompt,
        "seed": ep.seed,
    });
    std::fs::write(dir.join("episode.json"), meta.to_string()).unwrap();
    let cat =
        |f: &dyn Fn(&Observation) -> Vec<u8>| -> Vec<u8> { ep.frames.iter().flat_map(f).collect() };
    std::fs::write(
        dir.join("images.u8"),
        cat(&|o| o.frame.images.first().map_or(vec![], |i| i.rgb.clone())),
    )
    .unwrap();
    std::fs::write(
        dir.join("proprio.f32"),
        cat(&|o| {
            o.frame
                .proprio
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect()
        }),
    )
    .unwrap();
    std::fs::write(
        dir.join("env_state.f64"),
        cat(&|o| o.frame.state.iter().flat_map(|v| v.to_le_bytes()).collect()),
    )
    .unwrap();
}

/// openpi's client replays `ep` through the server at `port` (`mode`: `replay`, a message per
/// chunk, or `lerobot`, python/storm_serve_lerobot.py a step at a time); the served actions.
fn openpi_replay(
    venv: &Path,
    mode: &str,
    port: u16,
    ep: &Episode,
    dir: &Path,
    api_key: Option<&str>,
) -> Vec<f32> {
    write_episode(ep, dir);
    let out = dir.join(format!("served-{mode}.f32"));
    let mut cmd = Command::new(venv.join("bin/python"));
    cmd.arg(repo().join("tests/serve_client.py"))
        .args([mode, "--port", &port.to_string(), "--episode"])
        .arg(dir)
        .arg("--out")
        .arg(&out);
    if let Some(k) = api_key {
        cmd.args(["--api-key", k]);
    }
    let o = cmd.output().unwrap();
    assert!(
        o.status.success(),
        "openpi client: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::read(&out)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

#[test]
fn openpi_client_plays_metaworld_episodes_through_the_server_action_for_action() {
    let Some(venv) = serve_venv() else { return };
    for (policy, episodes) in [
        (slots_policy(), slots_episodes().to_vec()),
        (state_policy(), play_in_process(state_policy())),
    ] {
        let mut server = Server::start(policy, &["--api-key", "k3y"]);
        for (i, ep) in episodes.iter().enumerate() {
            let dir = tmp_dir(&format!(
                "serve-openpi-{}-{i}",
                policy.file_name().unwrap().to_string_lossy()
            ));
            let want: Vec<f32> = ep.actions.iter().flatten().copied().collect();
            for mode in ["replay", "lerobot"] {
                let served = openpi_replay(&venv, mode, server.port, ep, &dir, Some("k3y"));
                assert_eq!(
                    served,
                    want,
                    "{mode}: {}: seed {}: served actions differ from the in-process policy's",
                    policy.display(),
                    ep.seed
                );
            }
            // One message per chunk of 10: steps 0, 10, 20.
            let log: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join("served-replay.f32.json")).unwrap(),
            )
            .unwrap();
            let steps: Vec<u64> = log["replies"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| r["step"].as_u64().unwrap())
                .collect();
            assert_eq!(steps, vec![0, 10, 20], "{log}");
            assert_eq!(log["metadata"]["n_action_steps"], 10);
        }
        server.assert_running();
    }
}

#[test]
fn hostile_messages_get_an_error_and_the_server_keeps_serving() {
    let ep = &slots_episodes()[0];
    let mut server = Server::start(
        slots_policy(),
        &["--max-message-mib", "1", "--workers", "2"],
    );
    // Not websocket at all: garbage where the HTTP upgrade goes.
    let mut raw = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    raw.write_all(b"\x00\xffnot http\r\n\r\n").unwrap();
    let mut sink = Vec::new();
    raw.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let _ = raw.read_to_end(&mut sink);
    drop(raw);

    let (mut ws, meta) = connect(server.port, None).unwrap();
    assert_eq!(meta.get("server"), Some(&Value::Str("storm")));
    assert_eq!(meta.get("n_action_steps"), Some(&Value::UInt(10)));
    let good = message(ep, &ep.frames[..1], true);
    let err = |ws: &mut Ws, m: Message, want: &str| {
        ws.send(m).unwrap();
        let e = reply(ws).expect_err("an error reply");
        assert!(e.contains(want), "{e:?} lacks {want:?}");
    };
    err(&mut ws, Message::binary(vec![0xc1, 0xff, 0x00]), "msgpack");
    err(
        &mut ws,
        Message::binary(good[..good.len() / 2].to_vec()),
        "truncated",
    );
    err(&mut ws, Message::text("hello"), "expected a binary");
    // A map without the observations.
    let mut w = Writer::new();
    w.map_len(2);
    w.str("prompt");
    w.str(&ep.prompt);
    w.str("reset");
    w.bool(true);
    err(
        &mut ws,
        Message::binary(w.buf),
        "`observation/state` is missing",
    );
    // Wrong dtype: float pixels.
    let img = &ep.frames[0].frame.images[0];
    let mut w = Writer::new();
    w.map_len(3);
    w.str(&format!("observation/images/{}", ep.camera));
    w.ndarray_f32(
        &[img.height, img.width, 3],
        &vec![0.5; img.height * img.width * 3],
    );
    w.str("observation/state");
    w.ndarray_f32(
        &[ep.frames[0].frame.proprio.len()],
        &ep.frames[0].frame.proprio,
    );
    w.str("reset");
    w.bool(true);
    err(&mut ws, Message::binary(w.buf), "pixels: send uint8 RGB");
    // Wrong shape: the proprioception one value short.
    let mut w = Writer::new();
    w.map_len(3);
    w.str(&format!("observation/images/{}", ep.camera));
    w.ndarray(&[img.height, img.width, 3], "|u1", &img.rgb);
    w.str("observation/state");
    let short = &ep.frames[0].frame.proprio[1..];
    w.ndarray_f32(&[short.len()], short);
    w.str("prompt");
    w.str(&ep.prompt);
    err(&mut ws, Message::binary(w.buf), "-d proprioception");
    // Valid, but no episode was started.
    err(
        &mut ws,
        Message::binary(message(ep, &ep.frames[..1], false)),
        "no episode",
    );
    // After all that, the episode plays exactly as in process.
    let mut r = Replay::new(ep);
    while !r.done() {
        r.step(&mut ws);
    }
    r.check();
    // Over the 1 MiB limit: an error, then the connection is closed.
    ws.send(Message::binary(vec![0x90; 3 << 19])).unwrap();
    match ws.read() {
        Ok(Message::Text(t)) => assert!(t.contains("limit"), "{t}"),
        other => panic!("oversize: {other:?}"),
    }
    assert!(
        !matches!(ws.read(), Ok(Message::Binary(_)) | Ok(Message::Text(_))),
        "closed after an oversize message"
    );
    drop(ws);
    // A new client is served as before.
    server.assert_running();
    let (mut ws, _) = connect(server.port, None).unwrap();
    let mut r = Replay::new(ep);
    r.step(&mut ws);
    assert_eq!(r.served[..10], ep.actions[..10]);
    server.assert_running();
}

#[test]
fn a_missing_or_wrong_api_key_is_refused_at_the_handshake() {
    let server = Server::start(slots_policy(), &["--api-key", "s3cret"]);
    assert_eq!(connect(server.port, None).err().as_deref(), Some("401"));
    assert_eq!(
        connect(server.port, Some("s3cres")).err().as_deref(),
        Some("401")
    );
    let (_, meta) = connect(server.port, Some("s3cret")).unwrap();
    assert_eq!(meta.get("server"), Some(&Value::Str("storm")));
}

#[test]
fn concurrent_clients_keep_their_own_history_and_a_slow_one_blocks_no_one() {
    let eps = slots_episodes();
    let server = Server::start(slots_policy(), &["--workers", "3"]);
    // A slow client: its message's frame header promises 64 KiB, 10 bytes come, then nothing.
    let (mut slow, _) = connect(server.port, None).unwrap();
    let s = slow.get_mut();
    s.write_all(&[0x82, 0x80 | 126, 0xff, 0xff, 1, 2, 3, 4])
        .unwrap();
    s.write_all(&[0u8; 10]).unwrap();
    s.flush().unwrap();
    // Two episodes played at once, messages interleaved, each on its own history.
    let (mut wa, _) = connect(server.port, None).unwrap();
    let (mut wb, _) = connect(server.port, None).unwrap();
    // Every worker is busy: a fourth client is refused at once, not queued.
    assert_eq!(connect(server.port, None).err().as_deref(), Some("503"));
    let (mut a, mut b) = (Replay::new(&eps[0]), Replay::new(&eps[1]));
    let t0 = Instant::now();
    while !a.done() || !b.done() {
        if !a.done() {
            a.step(&mut wa);
        }
        if !b.done() {
            b.step(&mut wb);
        }
    }
    a.check();
    b.check();
    assert!(
        t0.elapsed() < Duration::from_secs(120),
        "the slow client held the others up"
    );
    assert_ne!(eps[0].actions, eps[1].actions, "two different episodes");
    // The slow client leaves; its worker serves the next client.
    drop(slow);
    let t0 = Instant::now();
    let (mut wc, _) = loop {
        match connect(server.port, None) {
            Ok(c) => break c,
            Err(e) if t0.elapsed() < Duration::from_secs(30) => {
                assert_eq!(e, "503");
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => panic!("no worker freed: {e}\n{}", server.log()),
        }
    };
    let mut c = Replay::new(&eps[1]);
    c.step(&mut wc);
    assert_eq!(c.served[..10], eps[1].actions[..10]);
}
