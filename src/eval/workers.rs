//! Episodes in worker processes: `storm eval` plays every episode in a child process of the
//! `storm` binary (`--workers N` of them), each with its own interpreter and GL context (a GL
//! context does not survive a fork, and threads would serialise on the GIL). A worker that dies
//! takes only its episode in flight with it.
//!
//! Protocol, one JSON object per line: the parent writes a [`Job`] to the worker's stdin and
//! waits for its [`Reply`] on stdout, marked by [`PREFIX`] (the simulator's own prints share
//! stdout; unmarked lines are passed on to stderr). Closing stdin ends the worker.
//!
//! Failures: an episode whose simulator or policy raised comes back as a record with status
//! `error`; one whose worker died (a signal, an abort, the OOM killer) is recorded by the parent
//! with status `crashed` and the exit status, and a fresh worker takes over. Either way the
//! episode is queued again, as the next attempt, until `max_attempts`; then it is lost. A failed
//! attempt is never a success. A worker that dies three times in a row before it is ready is a
//! broken set-up (venv, policy) and stops the evaluation.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{mpsc, Mutex};

use serde::{Deserialize, Serialize};

use super::plan::GridItem;
use super::records::{EpisodeRecord, Manifest, Status};
use super::rollout::{play_episode, EpisodeOptions};
use super::sim::Sim;
use super::EvalError;
use crate::policy::Policy;

/// Marks the protocol's lines on a worker's stdout.
pub const PREFIX: &str = "@storm-eval ";
/// Test hook, read by workers: `K` makes a worker abort (a real process death, SIGABRT) at step
/// 2 of the first attempt of every episode with index K; `K:always` on every attempt.
pub const ABORT_ENV: &str = "STORM_EVAL_TEST_ABORT";
const STARTUP_FAILURES: usize = 3;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub item: GridItem,
    pub attempt: u32,
    /// Keep an MP4 of this episode.
    pub video: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reply {
    /// Started: interpreter up, policy source valid.
    Ready,
    /// Boxed: a record is large beside `Ready` (the JSON is the same).
    Record(Box<EpisodeRecord>),
}

/// Builds the policy for the task of a freshly built simulator.
pub type PolicyFactory = dyn Fn(&Manifest, &mut Sim) -> Result<Box<dyn Policy>, EvalError>;

fn send(reply: &Reply) {
    let line = serde_json::to_string(reply).expect("reply serialises");
    let mut out = std::io::stdout().lock();
    // A parent that went away leaves nobody to report to: the worker ends with the pipe.
    if writeln!(out, "{PREFIX}{line}")
        .and_then(|_| out.flush())
        .is_err()
    {
        std::process::exit(0);
    }
}

/// The worker side: serve jobs from stdin until it closes. `make_policy(task, sim)` builds the
/// policy for a task; the interpreter must be started.
pub fn serve(dir: &Path, worker: usize, make_policy: &PolicyFactory) -> Result<(), EvalError> {
    let m = Manifest::read(dir)?;
    let abort: Option<(usize, bool)> = std::env::var(ABORT_ENV).ok().and_then(|v| {
        let (k, always) = match v.split_once(':') {
            Some((k, "always")) => (k, true),
            _ => (v.as_str(), false),
        };
        Some((k.parse().ok()?, always))
    });
    send(&Reply::Ready);
    let mut current: Option<(Sim, Box<dyn Policy>)> = None;
    for line in std::io::stdin().lock().lines() {
        let line = line.map_err(|e| EvalError::Worker(format!("worker {worker}: stdin: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        let job: Job = serde_json::from_str(&line)
            .map_err(|e| EvalError::Worker(format!("worker {worker}: bad job `{line}`: {e}")))?;
        let item = &job.item;
        if current.as_ref().map(|(s, _)| s.task()) != Some(item.task.as_str()) {
            // Close the old simulator (and its GL context) before the next one starts.
            current = None;
        }
        let result = (|| -> Result<EpisodeRecord, EvalError> {
            if current.is_none() {
                let mut sim = m.sim.build(&item.task)?;
                let policy = make_policy(&m, &mut sim)?;
                current = Some((sim, policy));
            }
            let (sim, policy) = current.as_mut().expect("built above");
            let opts = EpisodeOptions {
                stop_at_success: m.stop_at_success,
                keep_frames: false,
                video_camera: job.video.then(|| m.sim.render.cameras[0].clone()),
                masks: false,
                // A rerun build records the kept episodes with the slot masks over the frames.
                recording: (job.video && cfg!(feature = "rerun"))
                    .then(|| dir.join(recording_path(item))),
            };
            let spec = crate::envs::EpisodeSpec {
                seed: item.seed,
                shift: item.shift,
            };
            let out = play_episode(sim.env(), policy.as_mut(), &spec, &opts, |t| {
                if let Some((k, always)) = abort {
                    if t == 2 && item.episode == k && (always || job.attempt == 0) {
                        std::process::abort();
                    }
                }
            })?;
            let video = if job.video {
                let rel = video_path(item);
                crate::envs::video::write_mp4(&dir.join(&rel), &out.video, m.sim.fps())?;
                Some(rel)
            } else {
                None
            };
            let recording = opts.recording.as_ref().map(|_| recording_path(item));
            Ok(EpisodeRecord {
                task: item.task.clone(),
                shift: item.shift,
                episode: item.episode,
                seed: item.seed,
                attempt: job.attempt,
                status: Status::Ok,
                success: out.success,
                success_step: out.success_step,
                steps: out.steps,
                params: out.params,
                wall_s: out.wall_s,
                failure: (!out.success)
                    .then(|| format!("no success within the horizon ({} steps)", out.steps)),
                video,
                recording,
                worker,
            })
        })();
        let record = match result {
            Ok(r) => r,
            Err(e) => {
                // The simulator may be in any state after an exception: start it afresh.
                current = None;
                EpisodeRecord::failed(item, job.attempt, Status::Error, e.to_string(), worker)
            }
        };
        send(&Reply::Record(Box::new(record)));
    }
    Ok(())
}

/// `videos/<task>/<shift>/episode-<k>.mp4` (`:` of a shift name becomes `-`).
pub fn video_path(item: &GridItem) -> String {
    format!("{}.mp4", episode_stem(item))
}

/// `videos/<task>/<shift>/episode-<k>.rrd`, next to the episode's MP4.
pub fn recording_path(item: &GridItem) -> String {
    format!("{}.rrd", episode_stem(item))
}

fn episode_stem(item: &GridItem) -> String {
    format!(
        "videos/{}/{}/episode-{:03}",
        item.task,
        item.shift.to_string().replace(':', "-"),
        item.episode
    )
}

enum Msg {
    Record(EpisodeRecord),
    Fatal(String),
}

/// The parent side: play `jobs` on `workers` processes made by `spawn(i)` (a `storm eval`
/// worker command line; stdin/stdout are set here), handing each finished attempt to
/// `on_record` in the calling thread, as it arrives.
pub fn run_pool(
    jobs: Vec<Job>,
    workers: usize,
    max_attempts: u32,
    spawn: &(dyn Fn(usize) -> Command + Sync),
    mut on_record: impl FnMut(&EpisodeRecord) -> Result<(), EvalError>,
) -> Result<(), EvalError> {
    let workers = workers.clamp(1, jobs.len().max(1));
    let queue = Mutex::new(jobs.into_iter().collect::<VecDeque<Job>>());
    let (tx, rx) = mpsc::channel::<Msg>();
    std::thread::scope(|scope| -> Result<(), EvalError> {
        for i in 0..workers {
            let tx = tx.clone();
            let queue = &queue;
            scope.spawn(move || {
                if let Err(e) = drive(i, queue, max_attempts, spawn, &tx) {
                    let _ = tx.send(Msg::Fatal(e));
                }
            });
        }
        drop(tx);
        let mut first_error = None;
        for msg in rx {
            match msg {
                Msg::Record(r) => {
                    if let Err(e) = on_record(&r) {
                        first_error.get_or_insert(e);
                        queue.lock().expect("queue lock").clear();
                    }
                }
                Msg::Fatal(e) => {
                    first_error.get_or_insert(EvalError::Worker(e));
                    queue.lock().expect("queue lock").clear();
                }
            }
        }
        first_error.map_or(Ok(()), Err)
    })
}

/// One worker slot: keep a child process running and feed it jobs until the queue is empty.
fn drive(
    i: usize,
    queue: &Mutex<VecDeque<Job>>,
    max_attempts: u32,
    spawn: &(dyn Fn(usize) -> Command + Sync),
    tx: &mpsc::Sender<Msg>,
) -> Result<(), String> {
    let pop = || queue.lock().expect("queue lock").pop_front();
    let retry = |job: Job| {
        if job.attempt + 1 < max_attempts {
            queue.lock().expect("queue lock").push_back(Job {
                attempt: job.attempt + 1,
                ..job
            });
        }
    };
    let mut startup_failures = 0;
    'respawn: loop {
        if queue.lock().expect("queue lock").is_empty() {
            return Ok(());
        }
        let mut child = spawn(i)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("starting worker {i}: {e}"))?;
        let mut stdin = child.stdin.take().expect("piped");
        let mut lines = BufReader::new(child.stdout.take().expect("piped")).lines();
        // Next protocol reply, passing the simulator's own output on to stderr; None at EOF.
        let mut next = || -> Option<Reply> {
            for line in lines.by_ref() {
                let line = line.ok()?;
                match line.find(PREFIX) {
                    Some(at) => {
                        let (before, msg) = line.split_at(at);
                        if !before.is_empty() {
                            eprintln!("{before}");
                        }
                        return serde_json::from_str(&msg[PREFIX.len()..]).ok();
                    }
                    None => eprintln!("{line}"),
                }
            }
            None
        };
        if next() != Some(Reply::Ready) {
            let status = child.wait().map_err(|e| e.to_string())?;
            startup_failures += 1;
            if startup_failures >= STARTUP_FAILURES {
                return Err(format!(
                    "worker {i} died before it was ready {STARTUP_FAILURES} times in a row \
                     (last: {status}); its error is above"
                ));
            }
            continue 'respawn;
        }
        startup_failures = 0;
        while let Some(job) = pop() {
            let line = serde_json::to_string(&job).expect("job serialises");
            let sent = writeln!(stdin, "{line}")
                .and_then(|_| stdin.flush())
                .is_ok();
            let reply = if sent { next() } else { None };
            match reply {
                Some(Reply::Record(r)) => {
                    if r.status != Status::Ok {
                        retry(job);
                    }
                    if tx.send(Msg::Record(*r)).is_err() {
                        return Ok(());
                    }
                }
                _ => {
                    // EOF (or garbage): the worker is gone with this episode.
                    let _ = child.kill();
                    let status = child.wait().map_err(|e| e.to_string())?;
                    let r = EpisodeRecord::failed(
                        &job.item,
                        job.attempt,
                        Status::Crashed,
                        format!("worker process died during the episode ({status})"),
                        i,
                    );
                    retry(job);
                    if tx.send(Msg::Record(r)).is_err() {
                        return Ok(());
                    }
                    continue 'respawn;
                }
            }
        }
        drop(stdin);
        let status = child.wait().map_err(|e| e.to_string())?;
        if !status.success() {
            return Err(format!(
                "worker {i} exited with {status} after its last episode"
            ));
        }
        return Ok(());
    }
}
