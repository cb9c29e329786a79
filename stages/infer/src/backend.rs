//! The only file that names a burn backend (our rule: one place to change when burn's API does).
//! burn 0.22 chooses the backend at run time through `Device`; cargo features decide which
//! constructors exist.

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::InferError;

/// Which compute backend runs the U-Net.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// burn `flex`: pure-Rust CPU (default; always built).
    #[default]
    Flex,
    /// burn `wgpu` (cargo feature `wgpu`): any Vulkan/Metal/DX12 adapter, including Mesa's
    /// lavapipe. lavapipe caps storage buffers at 128 MiB, so 128³ inputs fail there; 64³ runs.
    Wgpu,
}

impl BackendKind {
    /// Whether this build can run the backend.
    pub fn is_built(self) -> bool {
        match self {
            BackendKind::Flex => true,
            BackendKind::Wgpu => cfg!(feature = "wgpu"),
        }
    }
}

/// The default device of this build (flex).
pub(crate) fn device() -> Device {
    Device::flex()
}

/// The device for `kind`, or an error when the feature is not built.
pub(crate) fn device_for(kind: BackendKind) -> Result<Device, InferError> {
    match kind {
        BackendKind::Flex => Ok(Device::flex()),
        BackendKind::Wgpu => wgpu_device(),
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device, InferError> {
    // cubecl-wgpu requests the adapter's own limits (`required_limits: adapter.limits()`), so
    // the largest buffer the adapter allows is already available; `crate::wgpu_limits`
    // checks them against what an input size needs before a run.
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device() -> Result<Device, InferError> {
    Err(InferError::BackendNotBuilt { backend: "wgpu" })
}
