//! The run's log, `<run>/train.log`: every line robofft prints for a run (its `[finetune]`, `[it …]`, `[eval]`
//! lines, warnings, the plain progress lines, and the `tracing` events `RUST_LOG` lets through) is also
//! appended there, each with its UTC time, `2026-12-23T21:10:00.123Z <line>`. A resume appends to the same file,
//! so an interrupted and resumed run's log stays whole. Outside a run (nothing open) lines go to the console
//! only. Print with [`say!`](crate::say) (stdout) and [`say_err!`](crate::say_err) (stderr).

use anyhow::Result;
use std::io::Write;
use std::sync::Mutex;

/// The run log's file name in the run directory.
pub const FILE: &str = "train.log";

static SINK: Mutex<Option<std::fs::File>> = Mutex::new(None);

/// Now in UTC to the millisecond, RFC 3339: `2026-12-23T21:10:00.123Z`.
pub fn utc_now_rfc3339() -> String {
    let f = time::macros::format_description!("[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z");
    time::OffsetDateTime::now_utc().format(&f).unwrap_or_default()
}

/// Starts appending to `<run>/train.log` (made if missing, never through a link).
pub fn open(rd: &crate::run_dir::RunDir) -> Result<()> {
    let f = crate::run_dir::open_append(&rd.root.join(FILE))?;
    *SINK.lock().unwrap_or_else(|e| e.into_inner()) = Some(f);
    Ok(())
}

/// Stops appending (the run is over).
pub fn close() {
    *SINK.lock().unwrap_or_else(|e| e.into_inner()) = None;
}

/// Appends `text` (one or more lines) to the open log with the current UTC time on each line; a failed write
/// is reported once on stderr and closes the log, never stopping the run.
pub fn line(text: &str) {
    let mut sink = SINK.lock().unwrap_or_else(|e| e.into_inner());
    let Some(f) = sink.as_mut() else { return };
    let stamp = utc_now_rfc3339();
    let mut out = String::with_capacity(text.len() + 32);
    for l in text.trim_end_matches('\n').split('\n') {
        out.push_str(&stamp);
        out.push(' ');
        out.push_str(l.trim_start_matches('\r'));
        out.push('\n');
    }
    if let Err(e) = f.write_all(out.as_bytes()) {
        *sink = None;
        eprintln!("warning: writing the run log failed ({e}); the run goes on without it");
    }
}

/// The log as a `tracing` writer: events `RUST_LOG` lets through land in train.log too (their formatter
/// stamps their time). Outside a run it writes nothing.
pub struct TracingSink;

impl Write for TracingSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let mut sink = SINK.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(f) = sink.as_mut() {
            f.write_all(buf)?;
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// `println!` that also appends the line to the run's log.
#[macro_export]
macro_rules! say {
    ($($t:tt)*) => {{
        let s = format!($($t)*);
        println!("{s}");
        $crate::log::line(&s);
    }};
}

/// `eprintln!` that also appends the line to the run's log.
#[macro_export]
macro_rules! say_err {
    ($($t:tt)*) => {{
        let s = format!($($t)*);
        eprintln!("{s}");
        $crate::log::line(&s);
    }};
}
