//! Device selection. The PyPI libtorch splits CUDA into `libtorch_cuda.so`, which the linker
//! drops from binaries that never call into it directly; CUDA is then invisible to libtorch.
//! Asking for a CUDA device loads that library first (from the rpath the build recorded).

use tch::Device;

/// Which implementation computes the trainer's hot passes: libtorch's ops, or (CPU only) the
/// hand-written dense passes (docs/design.md, "Training passes"), which compute the same sums
/// to float rounding with a fraction of libtorch's per-op cost. CUDA keeps libtorch's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    Libtorch,
    Dense,
}

impl Pass {
    /// Dense on the CPU, libtorch elsewhere.
    pub fn for_device(device: Device) -> Self {
        if device == Device::Cpu {
            Self::Dense
        } else {
            Self::Libtorch
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DeviceError {
    #[error("unknown device `{0}` (cpu, cuda or cuda:N)")]
    Unknown(String),
    #[error("device `{device}` requested but CUDA is not available: {reason}")]
    Unavailable { device: String, reason: String },
}

/// Load libtorch's CUDA backend into the process (idempotent). Returns why it failed.
fn load_cuda_backend() -> Result<(), String> {
    let name = c"libtorch_cuda.so";
    // SAFETY: dlopen with a valid NUL-terminated name; the handle is kept for the process.
    let handle = unsafe { libc::dlopen(name.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if handle.is_null() {
        // SAFETY: dlerror returns a thread-local C string or null.
        let err = unsafe { libc::dlerror() };
        let reason = if err.is_null() {
            "dlopen failed".to_string()
        } else {
            // SAFETY: non-null dlerror results are valid C strings.
            unsafe { std::ffi::CStr::from_ptr(err) }.to_string_lossy().into_owned()
        };
        return Err(reason);
    }
    Ok(())
}

/// `cpu`, `cuda` or `cuda:N`.
pub fn parse_device(name: &str) -> Result<Device, DeviceError> {
    let device = match name {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => Device::Cuda(0),
        _ => name
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .map(Device::Cuda)
            .ok_or_else(|| DeviceError::Unknown(name.into()))?,
    };
    let unavailable = |reason: String| DeviceError::Unavailable { device: name.into(), reason };
    load_cuda_backend().map_err(unavailable)?;
    let count = tch::Cuda::device_count();
    match device {
        Device::Cuda(i) if (i as i64) < count => Ok(device),
        _ => Err(unavailable(format!("{count} CUDA device(s) visible"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_missing_cuda_is_an_error() {
        assert_eq!(parse_device("cpu"), Ok(Device::Cpu));
        assert!(matches!(parse_device("tpu"), Err(DeviceError::Unknown(_))));
        assert!(matches!(parse_device("cuda:x"), Err(DeviceError::Unknown(_))));
        match parse_device("cuda") {
            Ok(d) => assert_eq!(d, Device::Cuda(0)),
            Err(e) => assert!(matches!(e, DeviceError::Unavailable { .. }), "{e}"),
        }
    }
}
