//! The worker process (`sdvt-train metaworld-worker`): embeds Python through pyo3, loads the
//! worker module (`trainer/python/sdvt_metaworld_worker.py`, compiled into the binary) and
//! forwards frames ([`super::frame`]) between its stdin/stdout and the module's
//! `handle(op, payload)`.
//!
//! The project venv's site-packages (recorded at build time as SDVT_PYTHON_SITE_PACKAGES, or
//! taken from the variable of that name at run time) goes first on sys.path, so metaworld is
//! found without activating the venv.

use super::frame::{read_frame, write_frame, Status};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::ffi::CString;

const MODULE: &str = include_str!("../../python/sdvt_metaworld_worker.py");

/// The site-packages directory the workers import from.
pub fn site_packages() -> Option<String> {
    std::env::var("SDVT_PYTHON_SITE_PACKAGES")
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| option_env!("SDVT_PYTHON_SITE_PACKAGES").map(str::to_owned))
}

fn describe(py: Python<'_>, err: &PyErr) -> String {
    let tb = err.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    format!("{tb}{err}")
}

/// The embedded interpreter must use the standard library of the Python it was built against,
/// not whichever `python3` comes first on PATH (call before the interpreter starts).
pub fn use_build_python_home() {
    if std::env::var_os("PYTHONHOME").is_none() {
        if let Some(home) = option_env!("SDVT_PYTHON_HOME") {
            std::env::set_var("PYTHONHOME", home);
        }
    }
}

fn load_module(py: Python<'_>) -> Result<Bound<'_, PyModule>, String> {
    embedded_module(py, MODULE, c"sdvt_metaworld_worker.py", c"sdvt_metaworld_worker")
}

/// A Python module compiled into this binary (`code`), loaded with the venv's site-packages
/// first on sys.path; an error is the Python traceback with a hint.
pub fn embedded_module<'py>(
    py: Python<'py>,
    code: &str,
    file: &std::ffi::CStr,
    name: &std::ffi::CStr,
) -> Result<Bound<'py, PyModule>, String> {
    let sys = py.import("sys").map_err(|e| describe(py, &e))?;
    if let Some(site) = site_packages() {
        let path = sys.getattr("path").map_err(|e| describe(py, &e))?;
        path.call_method1("insert", (0, site.as_str())).map_err(|e| describe(py, &e))?;
        // Process the directory's .pth files too.
        py.import("site").and_then(|s| s.call_method1("addsitedir", (site.as_str(),))).map_err(|e| describe(py, &e))?;
    }
    let code = CString::new(code).expect("no NUL in an embedded module");
    PyModule::from_code(py, &code, file, name).map_err(|e| {
        format!(
            "{}\n(loading the embedded module {file:?} with site-packages {:?}; the venv's packages are \
                 installed by `bash tools/setup.sh`)",
            describe(py, &e),
            site_packages()
        )
    })
}

/// Serve requests until stdin closes.
pub fn worker_main() -> anyhow::Result<()> {
    use_build_python_home();
    let mut input = std::io::BufReader::new(std::io::stdin().lock());
    let mut output = std::io::BufWriter::new(std::io::stdout().lock());
    let mut payload = Vec::new();
    Python::with_gil(|py| -> anyhow::Result<()> {
        let handle = match load_module(py).and_then(|m| m.getattr("handle").map_err(|e| describe(py, &e))) {
            Ok(h) => h,
            Err(message) => {
                // Answer every request with the reason, so the trainer reports it.
                // The trainer prints it; the worker exits without repeating it.
                while read_frame(&mut input, &mut payload)?.is_some() {
                    write_frame(&mut output, Status::Raised as u8, &[message.as_bytes()])?;
                }
                return Ok(());
            }
        };
        while let Some(op) = read_frame(&mut input, &mut payload)? {
            let answer = handle.call1((op, PyBytes::new(py, &payload)));
            let answer = answer.and_then(|a| a.extract::<(u8, Bound<'_, PyBytes>)>());
            match answer {
                Ok((status, bytes)) => write_frame(&mut output, status, &[bytes.as_bytes()])?,
                Err(e) => write_frame(&mut output, Status::Raised as u8, &[describe(py, &e).as_bytes()])?,
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metaworld::frame::Op;
    use std::collections::BTreeMap;

    /// The op and status tables of the Python worker, read from the module this binary embeds,
    /// are the Rust ones ([`Op`], [`Status`]).
    #[test]
    fn the_python_worker_uses_the_same_op_and_status_codes() {
        use_build_python_home();
        let rust_ops: BTreeMap<String, u8> = Op::ALL.iter().map(|&op| (op.python_name().into(), op as u8)).collect();
        let rust_statuses: BTreeMap<String, u8> =
            Status::ALL.iter().map(|&s| (s.python_name().into(), s as u8)).collect();
        Python::with_gil(|py| {
            let module = load_module(py).unwrap();
            let members = |enum_name: &str| -> BTreeMap<String, u8> {
                let class = module.getattr(enum_name).unwrap();
                let members = class.getattr("__members__").unwrap().call_method0("items").unwrap();
                members.try_iter().unwrap().map(|item| item.unwrap().extract::<(String, u8)>().unwrap()).collect()
            };
            assert_eq!(members("Op"), rust_ops);
            assert_eq!(members("Status"), rust_statuses);
        });
    }
}
