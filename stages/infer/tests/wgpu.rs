//! wgpu against flex on the 64³ golden case (feature `wgpu`).
//!
//! Runs when a Vulkan driver is installed (Mesa's lavapipe is enough:
//! `apt-get install mesa-vulkan-drivers libvulkan1`) or `PIPELINE_GPU_TESTS=1`; otherwise it
//! prints why and passes. `cargo test -p tavr-infer --release --features wgpu --test integration wgpu`.
//! 128³ is not tested here: lavapipe caps storage buffers at 128 MiB (`maxStorageBufferRange`
//! as `vulkaninfo` reports it for Mesa 22.3), and a 32 × 128³ f32 activation is 256 MiB.

use tavr_infer::{BackendKind, HeartModel, ModelFiles, NetConfig, Weights};

use crate::util::{checkpoint, max_abs_diff, read_f32};

fn vulkan_present() -> bool {
    if std::env::var_os("PIPELINE_GPU_TESTS").is_some() {
        return true;
    }
    ["/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"]
        .iter()
        .any(|d| {
            std::fs::read_dir(d)
                .map(|mut it| it.next().is_some())
                .unwrap_or(false)
        })
}

#[test]
fn wgpu_matches_flex_on_golden_64() {
    if !vulkan_present() {
        eprintln!(
            "skipped: no Vulkan ICD found (install mesa-vulkan-drivers or set PIPELINE_GPU_TESTS=1)"
        );
        return;
    }
    let files = ModelFiles {
        config: NetConfig::heart(8),
        weights: Weights::Torch { path: checkpoint() },
    };
    let input = read_f32("input");
    let flex = HeartModel::load(&files, BackendKind::Flex)
        .expect("flex")
        .predict(&input, 64, 10)
        .expect("flex run");
    let gpu = HeartModel::load(&files, BackendKind::Wgpu)
        .expect("wgpu")
        .predict(&input, 64, 10)
        .expect("wgpu run");
    let d_logits = max_abs_diff(&flex.logits, &gpu.logits);
    let d_field = max_abs_diff(&flex.field, &gpu.field);
    eprintln!(
        "wgpu vs flex 64³: logits {d_logits:.3e}, field {d_field:.3e}; wgpu net {:.2} s",
        gpu.net_s
    );
    assert!(
        d_logits <= 1e-3 && d_field <= 1e-3,
        "wgpu differs: logits {d_logits}, field {d_field}"
    );
}
