//! Progress for every long command: an indicatif bar when stderr is a terminal, and plain lines
//! at a steady interval when it is not (a file, a pipe, a CI log), as the training scripts users
//! know print them:
//!
//! ```text
//! pretrain loss L rec R sem S pen P: 120/1000 (12%), 10.4/s, ETA 1m25s
//! ```
//!
//! A bar prints nothing until its first update or one interval has passed, so a command that
//! hides its bar (`--quiet`: `finish_and_clear` at once) stays silent. The interval is 10 s, or
//! `$STORM_PROGRESS_INTERVAL` seconds (0: a line per update, which the tests use).

use std::io::IsTerminal;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressState, ProgressStyle};

const DEFAULT_INTERVAL: Duration = Duration::from_secs(10);

/// A progress display with the subset of indicatif's `ProgressBar` API the commands use.
pub struct Progress {
    inner: Inner,
}

enum Inner {
    Bar(ProgressBar),
    Plain(Arc<Plain>),
}

struct Plain {
    len: u64,
    interval: Duration,
    state: Mutex<PlainState>,
    wake: Condvar,
}

struct PlainState {
    what: String,
    pos: u64,
    start: Instant,
    last_line: Option<Instant>,
    finished: bool,
}

/// A progress display for `len` units of work, labelled `what`.
pub fn bar(len: u64, what: &str) -> Progress {
    if std::io::stderr().is_terminal() {
        Progress {
            inner: Inner::Bar(terminal_bar(len, what)),
        }
    } else {
        Progress::plain(len, what, interval_from_env())
    }
}

fn terminal_bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {rate} eta {eta}")
            .expect("valid template")
            // indicatif's own {per_sec} prints four decimals ("10,429.6009/s").
            .with_key("rate", |s: &ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = w.write_str(&format_rate(s.per_sec()));
            })
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn interval_from_env() -> Duration {
    std::env::var("STORM_PROGRESS_INTERVAL")
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map_or(DEFAULT_INTERVAL, Duration::from_secs_f64)
}

impl Progress {
    fn plain(len: u64, what: &str, interval: Duration) -> Self {
        let plain = Arc::new(Plain {
            len,
            interval,
            state: Mutex::new(PlainState {
                what: what.to_string(),
                pos: 0,
                start: Instant::now(),
                last_line: None,
                finished: false,
            }),
            wake: Condvar::new(),
        });
        // The ticker prints when no update came for an interval (a long LIBERO episode), so a
        // log never goes quiet for longer than that while work is going on.
        if !interval.is_zero() {
            let p = Arc::clone(&plain);
            std::thread::spawn(move || p.tick());
        }
        Self {
            inner: Inner::Plain(plain),
        }
    }

    pub fn inc(&self, n: u64) {
        match &self.inner {
            Inner::Bar(b) => b.inc(n),
            Inner::Plain(p) => p.update(|s| s.pos += n),
        }
    }

    pub fn set_position(&self, pos: u64) {
        match &self.inner {
            Inner::Bar(b) => b.set_position(pos),
            Inner::Plain(p) => p.update(|s| s.pos = pos),
        }
    }

    /// The label before the counts (pretrain puts its latest losses here).
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        match &self.inner {
            Inner::Bar(b) => b.set_message(msg),
            // A new label alone prints nothing: the line comes with the next count.
            Inner::Plain(p) => {
                if let Ok(mut s) = p.state.lock() {
                    s.what = msg;
                }
            }
        }
    }

    /// A message line: above the bar on a terminal, as it is in a log.
    pub fn println(&self, line: impl AsRef<str>) {
        match &self.inner {
            Inner::Bar(b) => b.println(line),
            Inner::Plain(p) => {
                // Under the lock, so it never lands inside a progress line of the ticker.
                let _guard = p.state.lock();
                eprintln!("{}", line.as_ref());
            }
        }
    }

    /// Done: the bar stays on screen; a plain log gets a last line with the total time.
    pub fn finish(&self) {
        match &self.inner {
            Inner::Bar(b) => b.finish(),
            Inner::Plain(p) => p.finish(true),
        }
    }

    /// Done: the bar disappears; a plain log gets its last line only if it showed progress.
    pub fn finish_and_clear(&self) {
        match &self.inner {
            Inner::Bar(b) => b.finish_and_clear(),
            Inner::Plain(p) => p.finish(false),
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // An error path drops the bar unfinished: stop the ticker without a last line.
        if let Inner::Plain(p) = &self.inner {
            if let Ok(mut s) = p.state.lock() {
                s.finished = true;
            }
            p.wake.notify_all();
        }
    }
}

impl Plain {
    fn update(&self, f: impl FnOnce(&mut PlainState)) {
        let Ok(mut s) = self.state.lock() else {
            return;
        };
        if s.finished {
            return;
        }
        f(&mut s);
        let due = s.last_line.is_none_or(|t| t.elapsed() >= self.interval);
        if due {
            self.print(&mut s, false);
        }
    }

    fn finish(&self, always: bool) {
        let Ok(mut s) = self.state.lock() else {
            return;
        };
        if s.finished {
            return;
        }
        if always || s.last_line.is_some() {
            self.print(&mut s, true);
        }
        s.finished = true;
        self.wake.notify_all();
    }

    fn tick(&self) {
        let Ok(mut s) = self.state.lock() else {
            return;
        };
        loop {
            let since = s.last_line.unwrap_or(s.start).elapsed();
            let wait = self.interval.saturating_sub(since);
            let (next, _) = match self
                .wake
                .wait_timeout(s, wait.max(Duration::from_millis(1)))
            {
                Ok(r) => r,
                Err(_) => return,
            };
            s = next;
            if s.finished {
                return;
            }
            if s.last_line.unwrap_or(s.start).elapsed() >= self.interval {
                self.print(&mut s, false);
            }
        }
    }

    fn print(&self, s: &mut PlainState, done: bool) {
        let elapsed = s.start.elapsed();
        let line = if done {
            format!(
                "{}: {}/{} done in {}",
                s.what,
                s.pos,
                self.len,
                format_duration(elapsed)
            )
        } else {
            progress_line(&s.what, s.pos, self.len, elapsed)
        };
        eprintln!("{line}");
        s.last_line = Some(Instant::now());
    }
}

/// `what: pos/len (pct%), rate, ETA t` (the rate and ETA once there is something to time).
pub fn progress_line(what: &str, pos: u64, len: u64, elapsed: Duration) -> String {
    let mut line = format!("{what}: {pos}/{len}");
    if len > 0 {
        line.push_str(&format!(" ({:.0}%)", 100.0 * pos as f64 / len as f64));
    }
    let secs = elapsed.as_secs_f64();
    if pos > 0 && secs > 0.0 {
        let rate = pos as f64 / secs;
        line.push_str(&format!(", {}", format_rate(rate)));
        if len > pos {
            let eta = Duration::from_secs_f64((len - pos) as f64 / rate);
            line.push_str(&format!(", ETA {}", format_duration(eta)));
        }
    }
    line
}

/// A rate with as many digits as it needs: `2,345/s`, `10.4/s`, `0.52/s`, or `48.0 s each` when
/// one unit takes longer than a second (LIBERO episodes).
pub fn format_rate(per_sec: f64) -> String {
    if !per_sec.is_finite() || per_sec <= 0.0 {
        "-/s".to_string()
    } else if per_sec >= 1000.0 {
        format!("{}/s", thousands(per_sec.round() as u64))
    } else if per_sec >= 10.0 {
        format!("{per_sec:.1}/s")
    } else if per_sec >= 0.5 {
        format!("{per_sec:.2}/s")
    } else {
        format!("{:.1} s each", 1.0 / per_sec)
    }
}

fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// `45s`, `3m05s`, `1h02m`.
pub fn format_duration(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_and_durations_read_as_a_person_writes_them() {
        assert_eq!(format_rate(10429.6009), "10,430/s");
        assert_eq!(format_rate(10.44), "10.4/s");
        assert_eq!(format_rate(0.52), "0.52/s");
        assert_eq!(format_rate(1.0 / 48.0), "48.0 s each");
        assert_eq!(format_duration(Duration::from_secs(185)), "3m05s");
        assert_eq!(format_duration(Duration::from_secs(3725)), "1h02m");
        assert_eq!(
            progress_line("pretrain", 120, 1000, Duration::from_secs(12)),
            "pretrain: 120/1000 (12%), 10.0/s, ETA 1m28s"
        );
        assert_eq!(
            progress_line("collect", 0, 5, Duration::ZERO),
            "collect: 0/5 (0%)"
        );
    }
}
