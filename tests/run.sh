#!/usr/bin/env bash
# The README's second command: install what the tests need, then run every check and test.
# Exit status is non-zero if anything fails. With CI=true a missing system dependency is an
# error, never a skipped test.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\n== %s\n' "$*"; }

# System packages the tests need (Debian names). Installed with apt-get when missing and we
# are root; otherwise we say what to install.
# (None yet: the Rust toolchain is all the current tests need. The kernels, Slurm, COLMAP and
# toolkit-comparison tests add mesa-vulkan-drivers, slurm-wlm, munge, colmap, python3-venv here.)
APT_PACKAGES=()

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

# Python tools in a venv under target/ (PyPI): kubernetes-validate for the manifest tests.
TOOLS=target/tools
if [[ ! -x $TOOLS/kv-venv/bin/kubernetes-validate ]]; then
  log "installing kubernetes-validate into $TOOLS/kv-venv"
  python3 -m venv "$TOOLS/kv-venv"
  "$TOOLS/kv-venv/bin/pip" install -q kubernetes-validate
fi
export X0_KUBERNETES_VALIDATE=$PWD/$TOOLS/kv-venv/bin/kubernetes-validate
command -v kubectl >/dev/null || { echo "kubectl is missing (the machine image ships it; apt-get install kubectl)" >&2; exit 1; }

# One shared target directory; tests are built once and run in parallel.
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

log "cargo fmt --check"
cargo fmt --all -- --check

log "cargo clippy --all-targets -- -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings

log "tests"
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --workspace --locked --no-fail-fast
else
  cargo test --workspace --locked --no-fail-fast
fi
