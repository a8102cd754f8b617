//! The child side of a Python-simulator worker: the robofft binary's hidden worker subcommand embeds the
//! interpreter, loads the module the handshake names and serves `Call`s of its functions from stdin. One
//! interpreter per process, because the GIL (and robosuite's global render lock) make threads useless for
//! parallel envs; the GIL is held only inside a request. Nothing here knows a simulator: arguments and
//! results cross as JSON, byte arrays as the frame's blob (see `protocol`).

use crate::protocol::{read_frame, write_frame, Reply, Request, BLOB_KEY};
use anyhow::{anyhow, Result};
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyBytes, PyDict, PyFloat, PyInt, PyList, PyModule, PyString, PyTuple};
use std::ffi::CString;
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::os::fd::FromRawFd;

pub fn run() -> Result<()> {
    // The protocol owns the original stdout; anything else writing to fd 1 (robosuite and LIBERO print
    // there) is sent to stderr instead, so it can never corrupt a frame.
    let proto_fd = unsafe { libc::dup(1) };
    if proto_fd < 0 || unsafe { libc::dup2(2, 1) } < 0 {
        return Err(anyhow!("could not redirect the worker's stdout"));
    }
    let mut out = BufWriter::new(unsafe { File::from_raw_fd(proto_fd) });
    let mut input = BufReader::new(std::io::stdin().lock());

    let Some((hello, _)) = read_frame::<_, Request>(&mut input)? else { return Ok(()) };
    let Request::Hello { module, source, sys_path, site } = hello else {
        write_frame(&mut out, &Reply::error("the first request to a simulator worker must be its handshake".into()), &[])?;
        return Ok(());
    };
    let loaded: PyResult<(Py<PyModule>, serde_json::Value)> = Python::attach(|py| {
        if let Some(site) = &site {
            py.import("site")?.call_method1("addsitedir", (site.as_str(),))?;
        }
        let path = py.import("sys")?.getattr("path")?;
        for (k, p) in sys_path.iter().enumerate() {
            path.call_method1("insert", (k, p.as_str()))?;
        }
        let m = match &source {
            Some(code) => {
                let code = CString::new(code.as_str()).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
                let file = CString::new(format!("{module}.py")).expect("a module name has no NUL");
                let name = CString::new(module.as_str()).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
                PyModule::from_code(py, &code, &file, &name)?
            }
            None => py.import(module.as_str())?,
        };
        let versions = if m.hasattr("versions")? { m.call_method0("versions")? } else { PyDict::new(py).into_any() };
        let mut v = to_json(&versions)?;
        let vi = py.version_info();
        if let serde_json::Value::Object(o) = &mut v {
            o.insert("python".into(), format!("{}.{}.{}", vi.major, vi.minor, vi.patch).into());
        }
        Ok((m.unbind(), v))
    });
    let module_obj = match loaded {
        Ok((m, versions)) => {
            write_frame(&mut out, &Reply { ok: true, value: Some(versions), ..Default::default() }, &[])?;
            m
        }
        Err(e) => {
            // Report the import failure in the handshake (and to any later request) instead of dying silently.
            let msg = Python::attach(|py| python_error(py, e));
            let reply = Reply::error(format!("the worker could not load its Python module `{module}`: {msg}"));
            write_frame(&mut out, &reply, &[])?;
            while let Some((_req, _)) = read_frame::<_, Request>(&mut input)? {
                write_frame(&mut out, &reply, &[])?;
            }
            return Ok(());
        }
    };

    while let Some((req, _blob)) = read_frame::<_, Request>(&mut input)? {
        let (method, args) = match req {
            Request::Exit => break,
            Request::Hello { .. } => {
                write_frame(&mut out, &Reply::error("a second handshake: this worker already serves a module".into()), &[])?;
                continue;
            }
            Request::Call { method, args } => (method, args),
        };
        let (reply, blob) = Python::attach(|py| match call(py, module_obj.bind(py), &method, &args) {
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

fn call(py: Python<'_>, m: &Bound<'_, PyModule>, method: &str, args: &[serde_json::Value]) -> PyResult<(Reply, Vec<u8>)> {
    let f = m.getattr(method)?;
    let args: Vec<Bound<'_, PyAny>> = args.iter().map(|a| to_python(py, a)).collect::<PyResult<_>>()?;
    let result = f.call1(PyTuple::new(py, args)?)?;
    let mut blob = Vec::new();
    let mut arrays = Vec::new();
    if let Ok(d) = result.cast::<PyDict>() {
        if let Some(items) = d.get_item(BLOB_KEY)? {
            for a in items.cast::<PyList>()?.iter() {
                if let Ok(b) = a.cast::<PyBytes>() {
                    arrays.push(vec![b.as_bytes().len()]);
                    blob.extend_from_slice(b.as_bytes());
                } else {
                    let a = a.cast::<PyArrayDyn<u8>>()?;
                    arrays.push(a.shape().to_vec());
                    blob.extend_from_slice(a.readonly().as_slice()?);
                }
            }
            let rest = d.copy()?;
            rest.del_item(BLOB_KEY)?;
            return Ok((Reply { ok: true, value: Some(to_json(rest.as_any())?), arrays, error: None }, blob));
        }
    }
    Ok((Reply { ok: true, value: Some(to_json(&result)?), ..Default::default() }, blob))
}

/// A JSON argument as a Python value: integers as `int`, other numbers as `float`.
fn to_python<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    use serde_json::Value as V;
    Ok(match v {
        V::Null => py.None().into_bound(py),
        V::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        V::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => u.into_pyobject(py)?.into_any(),
            (None, Some(i)) => i.into_pyobject(py)?.into_any(),
            _ => PyFloat::new(py, n.as_f64().unwrap_or(f64::NAN)).into_any(),
        },
        V::String(s) => PyString::new(py, s).into_any(),
        V::Array(a) => PyList::new(py, a.iter().map(|x| to_python(py, x)).collect::<PyResult<Vec<_>>>()?)?.into_any(),
        V::Object(o) => {
            let d = PyDict::new(py);
            for (k, x) in o {
                d.set_item(k, to_python(py, x)?)?;
            }
            d.into_any()
        }
    })
}

/// A Python result as JSON: floats exactly (no text round trip through Python), numpy arrays and scalars
/// through their `tolist()`.
fn to_json(obj: &Bound<'_, PyAny>) -> PyResult<serde_json::Value> {
    use serde_json::Value as V;
    let bad = |what: String| pyo3::exceptions::PyTypeError::new_err(what);
    if obj.is_none() {
        return Ok(V::Null);
    }
    if let Ok(b) = obj.cast::<PyBool>() {
        return Ok(V::Bool(b.is_true()));
    }
    if obj.cast::<PyInt>().is_ok() {
        return Ok(match obj.extract::<i64>() {
            Ok(i) => V::from(i),
            Err(_) => V::from(obj.extract::<u64>()?),
        });
    }
    if let Ok(f) = obj.cast::<PyFloat>() {
        let x = f.value();
        return serde_json::Number::from_f64(x).map(V::Number).ok_or_else(|| bad(format!("a non-finite float {x} cannot cross the protocol")));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(V::String(s.to_str()?.to_string()));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        let mut m = serde_json::Map::new();
        for (k, x) in d.iter() {
            m.insert(k.str()?.to_str()?.to_string(), to_json(&x)?);
        }
        return Ok(V::Object(m));
    }
    if let Ok(l) = obj.cast::<PyList>() {
        return Ok(V::Array(l.iter().map(|x| to_json(&x)).collect::<PyResult<_>>()?));
    }
    if let Ok(t) = obj.cast::<PyTuple>() {
        return Ok(V::Array(t.iter().map(|x| to_json(&x)).collect::<PyResult<_>>()?));
    }
    if obj.hasattr("tolist")? {
        return to_json(&obj.call_method0("tolist")?);
    }
    Err(bad(format!("a {} cannot cross the protocol (use JSON-like values; byte arrays go under `{BLOB_KEY}`)", obj.get_type().name()?)))
}
