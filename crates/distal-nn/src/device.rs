//! Where the models run: the CPU, or an NVIDIA GPU in a build with the
//! `cuda` feature (the CLI's `--device cpu|cuda|cuda:N`).
//!
//! ```
//! use distal_nn::device::DeviceSpec;
//! let d: DeviceSpec = "cuda:1".parse().unwrap();
//! assert_eq!(d, DeviceSpec::Cuda(1));
//! assert_eq!(d.to_string(), "cuda:1");
//! assert!("gpu".parse::<DeviceSpec>().is_err());
//! // A CPU-only build says so instead of failing later.
//! if !distal_nn::device::cuda_built() {
//!     assert!(DeviceSpec::Cuda(0).open().unwrap_err().to_string().contains("`cuda` feature"));
//! }
//! ```

use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Device};

/// A device by name: `cpu`, `cuda` (GPU 0) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    /// The CPU (candle's pure-Rust backend).
    #[default]
    Cpu,
    /// The CUDA GPU of this ordinal.
    Cuda(usize),
}

/// Why a device could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Not `cpu`, `cuda` or `cuda:N`.
    #[error("unknown device {0:?}: expected cpu, cuda or cuda:N (N = 0, 1, …)")]
    Parse(String),
    /// A GPU was asked of a build without the `cuda` feature.
    #[error(
        "--device {0}: this distal was built without the `cuda` feature; build it with \
         `eval \"$(tools/cuda/setup.sh)\" && cargo build --release --features cuda` \
         (README, \"On a GPU\"), or use --device cpu"
    )]
    NotBuilt(DeviceSpec),
    /// The CUDA driver could not open that GPU.
    #[error(
        "--device {spec}: could not open the GPU ({source}); check that the NVIDIA driver is \
         loaded and that `nvidia-smi` lists a GPU {ordinal}"
    )]
    Open {
        /// The device asked for.
        spec: DeviceSpec,
        /// Its ordinal.
        ordinal: usize,
        /// candle's (cudarc's) error.
        source: candle_core::Error,
    },
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => match t.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(Self::Cuda(n)),
                _ => Err(DeviceError::Parse(s.to_string())),
            },
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Opens the device: the CPU always; a GPU only in a `cuda` build with
    /// a driver that sees it.
    pub fn open(self) -> Result<Device, DeviceError> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(_) if !cuda_built() => Err(DeviceError::NotBuilt(self)),
            Self::Cuda(n) => Device::new_cuda(n).map_err(|source| DeviceError::Open {
                spec: self,
                ordinal: n,
                source,
            }),
        }
    }

    /// Whether this is a GPU.
    pub fn is_gpu(self) -> bool {
        matches!(self, Self::Cuda(_))
    }
}

/// Where a model runs and the dtype it computes in (the CLI's `--device`
/// and `--dtype`).
#[derive(Debug, Clone)]
pub struct Compute {
    /// The device.
    pub device: Device,
    /// The compute dtype (f32, or bf16 with f32 norms, softmax and heads).
    pub dtype: DType,
}

impl Compute {
    /// f32 on the CPU.
    pub fn cpu() -> Self {
        Self {
            device: Device::Cpu,
            dtype: DType::F32,
        }
    }

    /// Opens `spec` for computing in `dtype`.
    pub fn open(spec: DeviceSpec, dtype: DType) -> Result<Self, DeviceError> {
        Ok(Self {
            device: spec.open()?,
            dtype,
        })
    }
}

/// Parses a `--dtype` (`f32` or `bf16`).
pub fn parse_dtype(s: &str) -> Result<DType, String> {
    match s.trim().to_ascii_lowercase().as_str() {
        "f32" | "float32" => Ok(DType::F32),
        "bf16" | "bfloat16" => Ok(DType::BF16),
        _ => Err(format!("unknown dtype {s:?}: expected f32 or bf16")),
    }
}

/// Whether this build has the `cuda` feature.
pub fn cuda_built() -> bool {
    cfg!(feature = "cuda")
}

/// The device of a tensor, in [`DeviceSpec`]'s words (`cpu`, `cuda:N`,
/// or candle's own name for others).
pub fn describe(d: &Device) -> String {
    match d.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        other => format!("{other:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_devices() {
        for (s, d) in [
            ("cpu", DeviceSpec::Cpu),
            ("CPU", DeviceSpec::Cpu),
            ("cuda", DeviceSpec::Cuda(0)),
            ("cuda:0", DeviceSpec::Cuda(0)),
            ("cuda:3", DeviceSpec::Cuda(3)),
        ] {
            assert_eq!(s.parse::<DeviceSpec>().unwrap(), d, "{s}");
        }
        for s in ["", "gpu", "cuda:", "cuda:-1", "cuda:x", "metal", "cuda0"] {
            let e = s.parse::<DeviceSpec>().unwrap_err().to_string();
            assert!(e.contains("expected cpu, cuda or cuda:N"), "{s}: {e}");
        }
        assert_eq!(DeviceSpec::Cuda(2).to_string(), "cuda:2");
        assert_eq!(DeviceSpec::Cpu.to_string(), "cpu");
        assert_eq!(describe(&DeviceSpec::Cpu.open().unwrap()), "cpu");
    }

    #[test]
    fn a_gpu_is_a_clear_error_where_there_is_none() {
        if cuda_built() {
            // A GPU machine may open it; a CUDA build elsewhere must fail
            // with the driver's reason, not a panic.
            if let Err(e) = DeviceSpec::Cuda(64).open() {
                assert!(e.to_string().contains("nvidia-smi"), "{e}");
            }
        } else {
            let e = DeviceSpec::Cuda(0).open().unwrap_err().to_string();
            assert!(e.contains("without the `cuda` feature"), "{e}");
            assert!(e.contains("tools/cuda/setup.sh"), "{e}");
        }
    }
}
