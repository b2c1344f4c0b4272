//! The worker process (`sdvt-train metaworld-worker`): embeds Python through pyo3, loads the
//! worker module (`trainer/python/sdvt_metaworld_worker.py`, compiled into the binary) and
//! forwards frames between its stdin/stdout and the module's `handle(op, payload)`.
//!
//! The project venv's site-packages (recorded at build time as SDVT_PYTHON_SITE_PACKAGES, or
//! taken from the variable of that name at run time) goes first on sys.path, so metaworld is
//! found without activating the venv.

use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::ffi::CString;
use std::io::{Read, Write};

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

fn load(py: Python<'_>) -> Result<Bound<'_, PyAny>, String> {
    let sys = py.import("sys").map_err(|e| describe(py, &e))?;
    if let Some(site) = site_packages() {
        let path = sys.getattr("path").map_err(|e| describe(py, &e))?;
        path.call_method1("insert", (0, site.as_str())).map_err(|e| describe(py, &e))?;
        // Process the directory's .pth files too.
        py.import("site").and_then(|s| s.call_method1("addsitedir", (site.as_str(),))).map_err(|e| describe(py, &e))?;
    }
    let code = CString::new(MODULE).expect("no NUL in the worker module");
    let module =
        PyModule::from_code(py, &code, c"sdvt_metaworld_worker.py", c"sdvt_metaworld_worker").map_err(|e| {
            format!(
                "{}\n(loading the Meta-World worker module with site-packages {:?}; the venv's packages are \
                 installed by `bash tools/setup.sh`)",
                describe(py, &e),
                site_packages()
            )
        })?;
    module.getattr("handle").map_err(|e| describe(py, &e))
}

fn read_frame(input: &mut impl Read, payload: &mut Vec<u8>) -> std::io::Result<Option<u8>> {
    let mut header = [0u8; 5];
    match input.read_exact(&mut header) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(header[1..5].try_into().unwrap()) as usize;
    payload.resize(len, 0);
    input.read_exact(payload)?;
    Ok(Some(header[0]))
}

fn write_frame(out: &mut impl Write, status: u8, payload: &[u8]) -> std::io::Result<()> {
    out.write_all(&[status])?;
    out.write_all(&(payload.len() as u32).to_le_bytes())?;
    out.write_all(payload)?;
    out.flush()
}

/// Serve requests until stdin closes.
pub fn worker_main() -> anyhow::Result<()> {
    // The embedded interpreter must use the standard library of the Python it was built
    // against, not whichever `python3` comes first on PATH.
    if std::env::var_os("PYTHONHOME").is_none() {
        if let Some(home) = option_env!("SDVT_PYTHON_HOME") {
            std::env::set_var("PYTHONHOME", home);
        }
    }
    let mut input = std::io::BufReader::new(std::io::stdin().lock());
    let mut output = std::io::BufWriter::new(std::io::stdout().lock());
    let mut payload = Vec::new();
    Python::with_gil(|py| -> anyhow::Result<()> {
        let handle = match load(py) {
            Ok(h) => h,
            Err(message) => {
                // Answer every request with the reason, so the trainer reports it.
                // The trainer prints it; the worker exits without repeating it.
                while read_frame(&mut input, &mut payload)?.is_some() {
                    write_frame(&mut output, 1, message.as_bytes())?;
                }
                return Ok(());
            }
        };
        while let Some(op) = read_frame(&mut input, &mut payload)? {
            let answer = handle.call1((op, PyBytes::new(py, &payload)));
            let answer = answer.and_then(|a| a.extract::<(u8, Bound<'_, PyBytes>)>());
            match answer {
                Ok((status, bytes)) => write_frame(&mut output, status, bytes.as_bytes())?,
                Err(e) => write_frame(&mut output, 1, describe(py, &e).as_bytes())?,
            }
        }
        Ok(())
    })
}
