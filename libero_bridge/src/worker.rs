//! The child side: `robofft libero-worker` embeds the venv's interpreter, loads `python/libero_worker.py`
//! and serves requests from stdin. One interpreter per process, because the GIL and robosuite's global
//! render lock make threads useless for parallel envs; the GIL is held only inside a request.

use crate::protocol::{read_frame, write_frame, FrameMeta, Reply, Request};
use anyhow::{anyhow, Context, Result};
use numpy::{PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyModule};
use std::ffi::CString;
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::os::fd::FromRawFd;

pub const WORKER_PY: &str = include_str!("../python/libero_worker.py");

/// Environment variable through which the parent passes the venv's site-packages.
pub const SITE_ENV: &str = "ROBOFFT_LIBERO_SITE";

pub fn run() -> Result<()> {
    // The protocol owns the original stdout; anything else writing to fd 1 (robosuite and LIBERO print
    // there) is sent to stderr instead, so it can never corrupt a frame.
    let proto_fd = unsafe { libc::dup(1) };
    if proto_fd < 0 || unsafe { libc::dup2(2, 1) } < 0 {
        return Err(anyhow!("could not redirect the worker's stdout"));
    }
    let mut out = BufWriter::new(unsafe { File::from_raw_fd(proto_fd) });
    let mut input = BufReader::new(std::io::stdin().lock());
    let site = std::env::var(SITE_ENV).with_context(|| format!("{SITE_ENV} is not set: this command is started by robofft, not by hand"))?;

    let module: Result<Py<PyModule>> = Python::attach(|py| {
        let site_mod = py.import("site")?;
        site_mod.call_method1("addsitedir", (site.as_str(),))?;
        let code = CString::new(WORKER_PY)?;
        let m = PyModule::from_code(py, &code, c"libero_worker.py", c"libero_worker")?;
        Ok(m.unbind())
    });
    let module = match module {
        Ok(m) => Some(m),
        Err(e) => {
            // Report the import failure in the handshake instead of dying silently.
            let msg = format!("{e:#}");
            while let Some((_req, _)) = read_frame::<_, Request>(&mut input)? {
                write_frame(&mut out, &Reply::error(format!("the LIBERO worker could not load its Python side: {msg}")), &[])?;
            }
            return Ok(());
        }
    };
    let module = module.expect("checked above");

    while let Some((req, _blob)) = read_frame::<_, Request>(&mut input)? {
        if matches!(req, Request::Exit) {
            break;
        }
        let (reply, blob) = Python::attach(|py| match handle(py, module.bind(py), &req) {
            Ok(r) => r,
            Err(e) => (Reply::error(python_error(py, e)), Vec::new()),
        });
        write_frame(&mut out, &reply, &blob)?;
    }
    Ok(())
}

fn python_error(py: Python<'_>, e: PyErr) -> String {
    let tb = e.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    format!("{e}\n{tb}")
}

fn json_value(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<serde_json::Value> {
    let s: String = py.import("json")?.call_method1("dumps", (obj,))?.extract()?;
    serde_json::from_str(&s).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))
}

fn value_reply(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<(Reply, Vec<u8>)> {
    Ok((Reply { ok: true, value: Some(json_value(py, obj)?), ..Default::default() }, Vec::new()))
}

/// Converts the `_pack` dict into the frame header and the image blob.
fn frame(d: &Bound<'_, PyAny>) -> PyResult<(Reply, Vec<u8>)> {
    let d = d.cast::<PyDict>()?;
    let get = |k: &str| d.get_item(k)?.ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(k.to_string()));
    let mut meta = FrameMeta::default();
    let mut blob = Vec::new();
    for img in get("images")?.cast::<PyList>()?.iter() {
        let a = img.cast::<PyArray3<u8>>()?;
        let shape = a.shape();
        meta.images.push([shape[0], shape[1], shape[2]]);
        let ro = a.readonly();
        blob.extend_from_slice(ro.as_slice()?);
    }
    meta.eef_pos = get("eef_pos")?.extract::<Vec<f64>>()?.try_into().map_err(|_| pyo3::exceptions::PyValueError::new_err("eef_pos is not 3-D"))?;
    meta.eef_quat = get("eef_quat")?.extract::<Vec<f64>>()?.try_into().map_err(|_| pyo3::exceptions::PyValueError::new_err("eef_quat is not 4-D"))?;
    meta.gripper_qpos =
        get("gripper_qpos")?.extract::<Vec<f64>>()?.try_into().map_err(|_| pyo3::exceptions::PyValueError::new_err("gripper_qpos is not 2-D"))?;
    if let Some(v) = d.get_item("reward")? {
        meta.reward = v.extract()?;
    }
    if let Some(v) = d.get_item("done")? {
        meta.done = v.extract()?;
    }
    if let Some(v) = d.get_item("success")? {
        meta.success = v.extract()?;
    }
    if let Some(v) = d.get_item("python_seconds")? {
        meta.python_seconds = v.extract()?;
    }
    if let Some(v) = d.get_item("language")? {
        meta.language = Some(v.extract()?);
    }
    Ok((Reply { ok: true, frame: Some(meta), ..Default::default() }, blob))
}

fn handle(py: Python<'_>, m: &Bound<'_, PyModule>, req: &Request) -> PyResult<(Reply, Vec<u8>)> {
    match req {
        Request::Hello => {
            let v = m.call_method0("versions")?;
            let vi = py.version_info();
            let d = v.cast::<PyDict>()?;
            d.set_item("python", format!("{}.{}.{}", vi.major, vi.minor, vi.patch))?;
            value_reply(py, &v)
        }
        Request::DescribeSuite { suite } => value_reply(py, &m.call_method1("describe_suite", (suite.as_str(),))?),
        Request::Reset { slot, suite, task, init_state, num_steps_wait, resolution, seed, fast_render } => {
            frame(&m.call_method1("reset", (*slot, suite.as_str(), *task, *init_state, *num_steps_wait, *resolution, *seed, *fast_render))?)
        }
        Request::Step { slot, action } => frame(&m.call_method1("step", (*slot, action.clone()))?),
        Request::Close { slot } => {
            let slots = m.getattr("_slots")?;
            if let Some(s) = slots.cast::<PyDict>()?.get_item(*slot)? {
                s.call_method0("close")?;
                slots.del_item(*slot)?;
            }
            Ok((Reply { ok: true, ..Default::default() }, Vec::new()))
        }
        Request::RawState { slot } => value_reply(py, &m.call_method1("raw_state", (*slot,))?),
        Request::PlaceObject { slot, object, target, dz } => value_reply(py, &m.call_method1("place_object", (*slot, object.as_str(), target.as_str(), *dz))?),
        Request::GoalState { slot } => value_reply(py, &m.call_method1("goal_state", (*slot,))?),
        Request::Exit => Ok((Reply { ok: true, ..Default::default() }, Vec::new())),
    }
}
