#!/usr/bin/env bash
# Runs the whole test suite on a fresh Debian machine: set-up, then every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo test --workspace --release "$@"

# Opt-in: the wgpu backend on Mesa's lavapipe against flex (64³ golden case). Building burn's
# wgpu backend takes 22–48 min on 2 cores, so it is not part of the default run.
if [ "${TAVR_WGPU_TESTS:-0}" = 1 ]; then
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    dpkg -s mesa-vulkan-drivers libvulkan1 >/dev/null 2>&1 ||
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends mesa-vulkan-drivers libvulkan1
    cargo test --release -p tavr-infer --features wgpu --test integration wgpu
fi
