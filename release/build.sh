#!/usr/bin/env bash
# A release build of x0 for nodes without Rust: one x86_64 Linux binary linked against glibc
# 2.17's symbols (so it runs on CentOS 7, RHEL 8/9, Rocky, Ubuntu 18.04 and newer), with every
# GPU runtime (Vulkan through wgpu, CUDA, HIP: each loaded at run time, none needed to build).
# Built where Rust 1.95+ is (here, a login node, CI), copied to the cluster as a tarball.
#
#   bash release/build.sh            # -> target/dist/x0-VERSION-x86_64-linux-glibc2.17.tar.gz
#   GLIBC=2.28 FEATURES=wgpu,cuda bash release/build.sh
#
# zig (PyPI's `ziglang` wheel, in a venv under target/tools) is the C compiler and linker, through
# cargo-zigbuild (crates.io); both are installed when missing. The script refuses its own
# result if the binary asks for a newer glibc symbol than GLIBC, or does not run.
#   bash release/build.sh --check BIN  # only the glibc gate, on a binary built elsewhere
set -euo pipefail
cd "$(dirname "$0")/.."

# The newest glibc symbol version BIN needs must not be newer than GLIBC; BIN must start.
check() {
  local bin=$1 needed
  needed=$(objdump -T "$bin" | grep -o 'GLIBC_[0-9.]*' | sed 's/GLIBC_//' | sort -uV | tail -1)
  if [[ $(printf '%s\n%s\n' "$needed" "$GLIBC" | sort -V | tail -1) != "$GLIBC" ]]; then
    echo "$bin needs glibc $needed, newer than $GLIBC: some dependency links a newer symbol" >&2
    return 1
  fi
  "$bin" --version >/dev/null
  echo "$bin: needs glibc >= $needed"
}

GLIBC=${GLIBC:-2.17}
if [[ ${1:-} == --check ]]; then
  check "$2"
  exit
fi
FEATURES=${FEATURES:-wgpu,cuda,hip}
TARGET=x86_64-unknown-linux-gnu
TOOLS=target/tools
VERSION=$(cargo metadata --no-deps --format-version 1 |
  python3 -c 'import json,sys; print(next(p["version"] for p in json.load(sys.stdin)["packages"] if p["name"] == "x0"))')

if ! "$TOOLS/zig-venv/bin/python" -m ziglang version >/dev/null 2>&1; then
  echo "== installing zig (PyPI ziglang) into $TOOLS/zig-venv"
  python3 -m venv "$TOOLS/zig-venv"
  "$TOOLS/zig-venv/bin/pip" install -q ziglang
fi
# cargo-zigbuild finds zig through `python3 -m ziglang`: the venv's python first on PATH.
export PATH="$PWD/$TOOLS/zig-venv/bin:$PATH"
if ! command -v cargo-zigbuild >/dev/null; then
  echo "== installing cargo-zigbuild"
  cargo install --locked cargo-zigbuild
fi

echo "== x0 $VERSION for $TARGET with glibc $GLIBC, features $FEATURES"
cargo zigbuild --release --locked --bin x0 --no-default-features --features "$FEATURES" \
  --target "$TARGET.$GLIBC" --target-dir target/release-glibc
bin=target/release-glibc/$TARGET/release/x0

check "$bin"

name=x0-$VERSION-x86_64-linux-glibc$GLIBC
stage=target/dist/$name
rm -rf "$stage" && mkdir -p "$stage"
cp "$bin" README.md "$stage/"
cp -r slurm k8s containers "$stage/"
tar -C target/dist -czf "target/dist/$name.tar.gz" "$name"
(cd target/dist && sha256sum "$name.tar.gz" >"$name.tar.gz.sha256")
echo "target/dist/$name.tar.gz: $(du -h "$bin" | cut -f1) binary"
