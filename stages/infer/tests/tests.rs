//! Integration tests of tavr-infer (one test binary, ripgrep's layout).

/// PyTorch golden equivalence (fixtures from tests/fixtures/make_golden.py).
mod golden;
/// The `heart` stage end to end on a synthetic CT.
mod stage;
/// The differentiable host convolution against burn's conv3d autodiff.
mod train_ops;
/// Shared helpers.
mod util;
/// wgpu against flex (feature `wgpu`, ignored unless PIPELINE_GPU_TESTS=1 or lavapipe present).
#[cfg(feature = "wgpu")]
mod wgpu;
