//! Where the networks live and the updates run: `--device cpu|cuda|auto` (or `HEXGAIT_DEVICE`),
//! chosen once per process ([`select`]) and read wherever a learner, a checkpoint or an export
//! is loaded ([`device`]).
//!
//! The default is the CPU (our choice): it is what every machine has, and only there is a run
//! repeatable bit for bit (libtorch's CUDA kernels are not all deterministic). `cuda` is refused
//! with a clear error where libtorch sees no CUDA device; `auto` is the earlier behaviour
//! (CUDA when libtorch sees one, else the CPU).

use std::sync::OnceLock;

use tch::Device;

use crate::error::AgentError;

/// The environment variable that gives the device, and that `hexgait up` sets for its roles.
pub const DEVICE_ENV: &str = "HEXGAIT_DEVICE";

/// What `--device` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The CPU.
    #[default]
    Cpu,
    /// The first CUDA device; an error where there is none.
    Cuda,
    /// CUDA when libtorch sees a device, else the CPU.
    Auto,
}

impl DeviceChoice {
    /// Parses `cpu`, `cuda` or `auto`.
    pub fn parse(s: &str) -> Result<Self, AgentError> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            "auto" => Ok(Self::Auto),
            _ => Err(AgentError::config(
                "device",
                format!("unknown device {s:?}: cpu, cuda or auto"),
            )),
        }
    }

    /// The name [`DeviceChoice::parse`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::Auto => "auto",
        }
    }

    /// The device it gives on this machine.
    pub fn resolve(self) -> Result<Device, AgentError> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Auto => Ok(Device::cuda_if_available()),
            Self::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
            Self::Cuda => Err(AgentError::config(
                "device",
                "cuda was asked for, and libtorch sees no CUDA device here (no GPU, no driver, or \
                 a CPU-only libtorch); use --device cpu, or auto to take a GPU only where there is one",
            )),
        }
    }
}

static CHOSEN: OnceLock<(DeviceChoice, Device)> = OnceLock::new();

/// Fixes this process's device from `choice`; the first call decides, a later one with another
/// choice is an error.
pub fn select(choice: DeviceChoice) -> Result<Device, AgentError> {
    let device = choice.resolve()?;
    let &(first, d) = CHOSEN.get_or_init(|| (choice, device));
    if first != choice {
        return Err(AgentError::config(
            "device",
            format!(
                "this process already runs on --device {}; {} was asked later",
                first.name(),
                choice.name()
            ),
        ));
    }
    Ok(d)
}

/// This process's device: the one [`select`] fixed, else the CPU.
pub fn device() -> Device {
    CHOSEN.get().map_or(Device::Cpu, |c| c.1)
}

/// What [`select`] was given (the CPU when it was not called).
pub fn chosen() -> DeviceChoice {
    CHOSEN.get().map_or(DeviceChoice::Cpu, |c| c.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_choice_reads_back_and_junk_names_the_choices() {
        for c in [DeviceChoice::Cpu, DeviceChoice::Cuda, DeviceChoice::Auto] {
            assert_eq!(DeviceChoice::parse(c.name()).unwrap(), c);
        }
        let e = DeviceChoice::parse("gpu").unwrap_err().to_string();
        assert!(e.contains("cpu, cuda or auto"), "{e}");
    }

    #[test]
    fn cuda_resolves_only_where_libtorch_sees_a_device() {
        assert_eq!(DeviceChoice::Cpu.resolve().unwrap(), Device::Cpu);
        match DeviceChoice::Cuda.resolve() {
            Ok(d) => assert!(tch::Cuda::is_available() && d == Device::Cuda(0)),
            Err(e) => {
                assert!(!tch::Cuda::is_available());
                assert!(e.to_string().contains("no CUDA device"), "{e}");
            }
        }
        assert_eq!(
            DeviceChoice::Auto.resolve().unwrap(),
            Device::cuda_if_available()
        );
    }
}
