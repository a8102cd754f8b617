//! TensorBoard event files of a run, written from its metrics records:
//! ```text
//! <run>/tensorboard/events.out.tfevents.<unix time>.<host>.<pid>.robofft                 step = iteration
//! <run>/tensorboard/by_env_steps/events.out.tfevents.<unix time>.<host>.<pid>.robofft    step = env steps
//! ```
//! Every numeric value of a record is a scalar under its metrics.jsonl key (`eval/success`, `train/actor/ratio`,
//! `eval/success/<task>` on multi-task suites — RLinf's names), at step = the record's `iteration` as RLinf logs;
//! the second directory is a second TensorBoard run holding the same scalars against env steps (the x-axis of
//! the paper's curves). The resolved config is a text summary (`config`) at step 0. `iteration`, `env_steps`
//! and `wall_time` are the events' step and wall time, not scalars.
//!
//! metrics.jsonl is the record; the event files are a view of it. A run (re)writes them whole from metrics.jsonl
//! when it starts or resumes — after resume has cut metrics.jsonl back to its checkpoint — and then appends each
//! new record. So a resume, from the newest checkpoint or an older one, leaves exactly one value per step: the
//! earlier files are replaced (a new name sorting after them, then the old ones, robofft's own by their name,
//! removed), and a TensorBoard already watching purges the steps it sees again (its out-of-order-step rule).
//! `robofft tensorboard --run DIR` writes them for a run made before robofft wrote event files.
//!
//! The format: TFRecord framing (u64 length, masked CRC-32C of the length, the bytes, masked CRC-32C of the
//! bytes) around `tensorflow.Event` protobuf messages, declared here with prost's derive (no protoc).

use crate::run_dir::RunDir;
use anyhow::{Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The directory of a run's event files, and that of the env-steps view inside it.
pub const DIR: &str = "tensorboard";
pub const BY_ENV_STEPS: &str = "by_env_steps";
/// The metrics keys that are an event's step or wall time rather than scalars.
pub const NOT_SCALARS: [&str; 3] = [robofft_rl::metrics::ITERATION, robofft_rl::metrics::ENV_STEPS, WALL_TIME];
/// A metrics record's wall-clock time (Unix seconds), as TensorBoard's events carry it.
pub const WALL_TIME: &str = "wall_time";
/// The name robofft's event files end with: only files of this form (and its partial files) are ever replaced.
const SUFFIX: &str = ".robofft";
const PARTIAL: &str = ".events-partial";

/// The subset of TensorFlow's `event.proto`, `summary.proto`, `tensor.proto` and `tensor_shape.proto` that
/// scalars and text need; field numbers as TensorFlow declares them.
mod proto {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(string, optional, tag = "3")]
        pub file_version: Option<String>,
        #[prost(message, optional, tag = "5")]
        pub summary: Option<Summary>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        #[prost(string, tag = "1")]
        pub tag: String,
        #[prost(float, optional, tag = "2")]
        pub simple_value: Option<f32>,
        #[prost(message, optional, tag = "8")]
        pub tensor: Option<Tensor>,
        #[prost(message, optional, tag = "9")]
        pub metadata: Option<SummaryMetadata>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SummaryMetadata {
        #[prost(message, optional, tag = "1")]
        pub plugin_data: Option<PluginData>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct PluginData {
        #[prost(string, tag = "1")]
        pub plugin_name: String,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Tensor {
        /// `DataType`: 7 is DT_STRING.
        #[prost(int32, tag = "1")]
        pub dtype: i32,
        /// A scalar: the shape message present with no dimensions.
        #[prost(message, optional, tag = "2")]
        pub tensor_shape: Option<TensorShape>,
        #[prost(bytes = "vec", repeated, tag = "8")]
        pub string_val: Vec<Vec<u8>>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShape {}
}

const DT_STRING: i32 = 7;

/// TFRecord's CRC: CRC-32C, rotated and offset so that a CRC of data holding CRCs stays well distributed.
fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// One TFRecord around an event.
fn frame(event: &proto::Event, out: &mut Vec<u8>) {
    use prost::Message;
    let data = event.encode_to_vec();
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(&data);
    out.extend_from_slice(&masked_crc(&data).to_le_bytes());
}

fn scalar_event(step: i64, wall_time: f64, scalars: &[(String, f32)]) -> proto::Event {
    let value = scalars.iter().map(|(tag, v)| proto::Value { tag: tag.clone(), simple_value: Some(*v), ..Default::default() }).collect();
    proto::Event { wall_time, step, file_version: None, summary: Some(proto::Summary { value }) }
}

fn text_event(step: i64, wall_time: f64, tag: &str, text: &str) -> proto::Event {
    let value = proto::Value {
        tag: tag.to_string(),
        tensor: Some(proto::Tensor { dtype: DT_STRING, tensor_shape: Some(proto::TensorShape {}), string_val: vec![text.as_bytes().to_vec()] }),
        metadata: Some(proto::SummaryMetadata { plugin_data: Some(proto::PluginData { plugin_name: "text".into() }) }),
        ..Default::default()
    };
    proto::Event { wall_time, step, file_version: None, summary: Some(proto::Summary { value: vec![value] }) }
}

/// A record's scalars: its numeric values but the step and time keys, in the record's key order.
pub fn scalars(record: &serde_json::Value) -> Vec<(String, f32)> {
    let Some(map) = record.as_object() else { return vec![] };
    map.iter().filter(|(k, _)| !NOT_SCALARS.contains(&k.as_str())).filter_map(|(k, v)| Some((k.clone(), v.as_f64()? as f32))).collect()
}

/// Now as Unix seconds (an event's and a metrics record's wall time).
pub(crate) fn now_unix() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The host's name (the kernel's), for file names and provenance.
pub fn host_name() -> String {
    // The kernel's file, not a user's.
    #[allow(clippy::disallowed_methods)]
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).ok().filter(|s| !s.is_empty()).unwrap_or_else(|| "localhost".into())
}

/// The two event files a run appends to.
pub struct Board {
    files: [(PathBuf, std::fs::File); 2],
}

impl Board {
    /// Writes `<run>/tensorboard/` whole from `records` (the run's metrics.jsonl as it stands) and the resolved
    /// config, replacing the event files robofft wrote there before, and opens the new files for appending.
    pub fn rebuild(rd: &RunDir, records: &[serde_json::Value], config_toml: &str) -> Result<Self> {
        let dirs = [rd.subdir(DIR)?, rd.subdir(&format!("{DIR}/{BY_ENV_STEPS}"))?];
        let t0 = records.first().and_then(|r| r[WALL_TIME].as_f64()).unwrap_or_else(now_unix);
        let name = format!("events.out.tfevents.{:010}.{}.{}{SUFFIX}", now_unix() as u64, host_name(), std::process::id());
        let mut files = Vec::new();
        for (view, dir) in dirs.iter().enumerate() {
            let mut bytes = Vec::new();
            frame(&proto::Event { wall_time: t0, step: 0, file_version: Some("brain.Event:2".into()), summary: None }, &mut bytes);
            frame(&text_event(0, t0, "config", &format!("```toml\n{config_toml}\n```")), &mut bytes);
            for r in records {
                if let Some(e) = record_event(r, view) {
                    frame(&e, &mut bytes);
                }
            }
            let earlier = own_files(dir)?;
            let path = dir.join(&name);
            let (tmp, mut f) = robofft_model::fsio::create_temp_beside(&dir.join(PARTIAL))?;
            f.write_all(&bytes).and_then(|_| f.sync_data()).with_context(|| format!("writing {}", tmp.display()))?;
            drop(f);
            std::fs::rename(&tmp, &path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
            for old in earlier.into_iter().filter(|p| p != &path) {
                std::fs::remove_file(&old).with_context(|| format!("removing the replaced event file {}", old.display()))?;
            }
            let f = crate::run_dir::open_append(&path)?;
            files.push((path, f));
        }
        let [a, b]: [(PathBuf, std::fs::File); 2] = files.try_into().map_err(|_| anyhow::anyhow!("two event files"))?;
        Ok(Self { files: [a, b] })
    }

    /// Appends one metrics record to both views (flushed: a kill loses at most the record being written).
    pub fn append(&mut self, record: &serde_json::Value) -> Result<()> {
        for (view, (path, f)) in self.files.iter_mut().enumerate() {
            if let Some(e) = record_event(record, view) {
                let mut bytes = Vec::new();
                frame(&e, &mut bytes);
                f.write_all(&bytes).and_then(|_| f.flush()).with_context(|| format!("appending to {}", path.display()))?;
            }
        }
        Ok(())
    }

    /// The event files (by iteration, by env steps).
    pub fn paths(&self) -> [&Path; 2] {
        [&self.files[0].0, &self.files[1].0]
    }
}

/// A record as an event of view 0 (step = iteration) or 1 (step = env steps); `None` without that step.
fn record_event(r: &serde_json::Value, view: usize) -> Option<proto::Event> {
    let key = if view == 0 { robofft_rl::metrics::ITERATION } else { robofft_rl::metrics::ENV_STEPS };
    let step = r[key].as_i64()?;
    Some(scalar_event(step, r[WALL_TIME].as_f64().unwrap_or_else(now_unix), &scalars(r)))
}

/// Whether a file name in a tensorboard directory is one robofft wrote: its event files or their partial files.
pub fn is_own_file(name: &str) -> bool {
    (name.starts_with("events.out.tfevents.") && name.ends_with(SUFFIX)) || name.strip_prefix(PARTIAL).is_some_and(|r| r.starts_with(".tmp"))
}

/// robofft's files in `dir` (regular files only: a link of that name is left alone, and the rebuild fails on it
/// only if it is in the way).
fn own_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let e = e?;
        if e.file_type()?.is_file() && is_own_file(&e.file_name().to_string_lossy()) {
            out.push(e.path());
        }
    }
    out.sort();
    Ok(out)
}

/// `robofft tensorboard --run DIR`: the event files of an existing run, from its metrics.jsonl and config.toml
/// (runs made before robofft wrote them, or after the files were removed). Holds the run's lock meanwhile.
pub fn write_for_run(root: &Path) -> Result<[PathBuf; 2]> {
    let cfg = root.join("config.toml");
    if !cfg.is_file() || !root.join("metrics.jsonl").is_file() {
        anyhow::bail!("{} is not a robofft run directory (it needs config.toml and metrics.jsonl)", root.display());
    }
    let rd = RunDir { root: root.to_path_buf() };
    rd.check_no_links()?;
    let _lock = rd.lock()?;
    let config = robofft_model::fsio::read_text(&cfg, robofft_model::fsio::MAX_TEXT_BYTES)?;
    let board = Board::rebuild(&rd, &rd.read_metrics()?, &config)?;
    let [a, b] = board.paths();
    Ok([a.to_path_buf(), b.to_path_buf()])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// TFRecord's masked CRC-32C of a known input: CRC-32C("123456789") = 0xE3069283 (the standard check value),
    /// masked by hand: rotr15 → 0x2507C60D, + 0xA282EAD8 = 0xC78AB0E5.
    #[test]
    fn masked_crc_of_the_check_value() {
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn scalars_leave_out_the_step_and_time_keys_and_non_numbers() {
        let r = serde_json::json!({"iteration": 3, "env_steps": 96, "wall_time": 1.5e9, "eval/success": 0.5, "note": "x", "train/actor/ratio": 1.0});
        assert_eq!(scalars(&r), vec![("eval/success".to_string(), 0.5), ("train/actor/ratio".to_string(), 1.0)]);
    }

    #[test]
    fn a_frame_holds_its_length_and_both_crcs() {
        let mut b = Vec::new();
        frame(&scalar_event(2, 1.0, &[("a".into(), 1.0)]), &mut b);
        let len = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        assert_eq!(b.len(), 8 + 4 + len + 4);
        assert_eq!(u32::from_le_bytes(b[8..12].try_into().unwrap()), masked_crc(&b[..8]));
        assert_eq!(u32::from_le_bytes(b[12 + len..].try_into().unwrap()), masked_crc(&b[12..12 + len]));
    }
}
