#!/usr/bin/env bash
# Installs what the pipeline and its tests need on a fresh Debian machine (run as root, or with
# sudo available). Idempotent: re-running it only checks that everything is there.
set -euo pipefail

# Debian packages: TetGen (linked through FFI by the calcification stage) and Python (CI's
# .ci/check-deps; the golden-value check scripts, optional at test time); Chromium opens the QC
# report headless in the end-to-end test; pydicom and numpy for Debian's python3, the
# reference of the DICOM read benchmark (stages/volume/benches/dicom_read.rs); VTK's Python
# bindings read the datasets of the report's ParaView time series (.pvd) in the cardiac-cycle
# test (pipeline/tests/e2e/beat.rs).
PACKAGES=(build-essential pkg-config libtet1.5-dev calculix-ccx slurmctld slurmd slurm-client munge chromium python3 python3-numpy python3-pydicom python3-vtk9)

missing=()
for p in "${PACKAGES[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

command -v cargo >/dev/null || {
    echo "error: cargo not found (hint: install Rust with rustup, https://rustup.rs)" >&2
    exit 1
}
# .ci/run lints with rustfmt and clippy; rustup's minimal profile has neither.
for tool in rustfmt clippy; do
    sub=$tool; [ "$tool" = rustfmt ] && sub=fmt
    cargo "$sub" --version >/dev/null 2>&1 || {
        command -v rustup >/dev/null && rustup component add "$tool" || {
            echo "error: cargo $sub not found (hint: rustup component add $tool)" >&2
            exit 1
        }
    }
done
