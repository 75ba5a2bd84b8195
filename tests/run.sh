#!/usr/bin/env bash
# The README's second command: install what the tests need, then run every check and test.
# Exit status is non-zero if anything fails. With CI=true a missing system dependency is an
# error, never a skipped test.
set -euo pipefail
cd "$(dirname "$0")/.."

# Each phase is stamped with the seconds since the start, so a slow CI says where it went.
log() { printf '\n== [%ds] %s\n' "$SECONDS" "$*"; }

# System packages the tests need (Debian names). Installed with apt-get when missing and we
# are root; otherwise we say what to install. mesa-vulkan-drivers + libvulkan1: the kernels run
# on Mesa lavapipe (software Vulkan); slurm-wlm + munge: the real single-node Slurm tests;
# colmap: dynamic onboarding's structure from motion (tests/sfm.rs).
# libosmesa6: the foreign renderer (pyrender on OSMesa) of tests/foreign.rs. openssl: the
# Kubernetes route's certificate, made as k8s/README.md says (tests/tls.rs). chromium: the
# report is opened in a real headless browser (tests/demo.rs).
APT_PACKAGES=(mesa-vulkan-drivers libvulkan1 slurm-wlm munge colmap libosmesa6 openssl chromium)

need_apt=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$p")
done
if ((${#need_apt[@]})); then
  if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
    log "installing ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
  else
    echo "missing system packages: ${need_apt[*]} (install them with apt-get as root)" >&2
    exit 1
  fi
fi

# Python tools in a venv under target/ (PyPI): kubernetes-validate for the manifest tests,
# plyfile for the gaussians.ply test, poselib and numpy for `x0 bench pnp --baseline-python`,
# spython and dockerfile-parse for the container definitions (tests/k8s.rs).
TOOLS=target/tools
if [[ ! -x $TOOLS/kv-venv/bin/kubernetes-validate ]] || ! "$TOOLS/kv-venv/bin/python" -c "import plyfile, poselib, numpy, spython, dockerfile_parse" 2>/dev/null; then
  log "installing kubernetes-validate, plyfile, poselib, numpy, spython and dockerfile-parse into $TOOLS/kv-venv"
  python3 -m venv "$TOOLS/kv-venv"
  "$TOOLS/kv-venv/bin/pip" install -q kubernetes-validate plyfile poselib numpy spython dockerfile-parse
fi
export X0_KUBERNETES_VALIDATE=$PWD/$TOOLS/kv-venv/bin/kubernetes-validate
export X0_PYTHON=$PWD/$TOOLS/kv-venv/bin/python
# The foreign renderer's venv (bench/foreign/make_foreign.py: pyrender, trimesh; pyopengl after
# pyrender, which pins a release whose OSMesa bindings lack what it needs) and its wheel cache.
if ! "$TOOLS/foreign-venv/bin/python" -c "import pyrender, trimesh, scipy, png" 2>/dev/null; then
  log "installing the foreign renderer into $TOOLS/foreign-venv"
  python3 -m venv "$TOOLS/foreign-venv"
  "$TOOLS/foreign-venv/bin/pip" install -q pyrender trimesh 'numpy<2' scipy pillow pypng
  "$TOOLS/foreign-venv/bin/pip" install -q 'pyopengl>=3.1.5' 2>/dev/null
fi
export X0_FOREIGN_PYTHON=$PWD/$TOOLS/foreign-venv/bin/python X0_FOREIGN_CACHE=$PWD/$TOOLS/foreign-cache
command -v kubectl >/dev/null || { echo "kubectl is missing (the machine image ships it; apt-get install kubectl)" >&2; exit 1; }

# One shared target directory; tests are built once and run in parallel.
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

# GPU kernel tests run on lavapipe: point the Vulkan loader at it alone, and keep Mesa's
# device-select layer quiet.
LVP_ICD=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
[[ -f $LVP_ICD ]] || { echo "lavapipe ICD $LVP_ICD is missing (apt-get install mesa-vulkan-drivers)" >&2; exit 1; }
export VK_DRIVER_FILES=$LVP_ICD VK_ICD_FILENAMES=$LVP_ICD NODEVICE_SELECT=1

log "cargo fmt --check"
cargo fmt --all -- --check

log "cargo clippy --all-targets -- -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings

# The CUDA and HIP runtimes must keep compiling without their vendor libraries, and a missing
# vendor library must be an error, never a crash (kernels/tests/vendor_libraries.rs; this machine
# has neither library). The kernel tests themselves run on CUDA or HIP only where such a GPU is
# (X0_TEST_BACKEND=cuda|hip, bench/device-check.sh); here they run on lavapipe.
log "cargo check --features cuda,hip"
cargo check --workspace --all-targets --locked --features cuda,hip
log "kernels: a missing CUDA or HIP library is an error"
cargo test -p x0-kernels --locked --features cuda,hip --test vendor_libraries --profile vendor-check

log "tests"
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --workspace --locked --no-fail-fast
else
  cargo test --workspace --locked --no-fail-fast
fi
log "done"
