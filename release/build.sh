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
#   bash release/build.sh --device-check  # the binary and the kernel test executables for a GPU
#                                         # machine without Rust, packed:
#                                         # -> target/device-check/bundle.tar.xz (see
#                                         # bench/device-check.sh)
set -euo pipefail
cd "$(dirname "$0")/.."

# The newest glibc symbol version BIN needs must not be newer than GLIBC; BIN must start
# (run with PROBE, `--version` unless given: a test executable takes `--list`).
check() {
  local bin=$1 probe=${2:---version} needed
  needed=$(objdump -T "$bin" | grep -o 'GLIBC_[0-9.]*' | sed 's/GLIBC_//' | sort -uV | tail -1)
  if [[ $(printf '%s\n%s\n' "$needed" "$GLIBC" | sort -V | tail -1) != "$GLIBC" ]]; then
    echo "$bin needs glibc $needed, newer than $GLIBC: some dependency links a newer symbol" >&2
    return 1
  fi
  "$bin" "$probe" >/dev/null
  echo "$bin: needs glibc >= $needed"
}

GLIBC=${GLIBC:-2.17}
if [[ ${1:-} == --check ]]; then
  check "$2"
  exit
fi
DEVICE_CHECK=0
[[ ${1:-} == --device-check ]] && DEVICE_CHECK=1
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

if ((DEVICE_CHECK)); then
  # The kernel tests, built once for every runtime (X0_TEST_BACKEND picks one at run time),
  # beside the binary; stripped so that the whole stays under the device tool's 64 MiB.
  echo "== the kernel test executables"
  dc=target/device-check
  rm -rf "$dc" && mkdir -p "$dc/tests"
  cargo zigbuild --release --locked -p x0-kernels --tests --no-default-features \
    --features "$FEATURES" --target "$TARGET.$GLIBC" --target-dir target/release-glibc \
    --message-format json-render-diagnostics |
    python3 -c 'import json,sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["kind"] == ["test"]:
        print(m["executable"])' >"$dc/tests.list"
  while read -r t; do
    case $(basename "$t") in splat_gpu-* | kernels_gpu-*) ;; *) continue ;; esac
    check "$t" --list >/dev/null
    cp "$t" "$dc/tests/$(basename "$t" | sed 's/-[0-9a-f]*$//')"
  done <"$dc/tests.list"
  rm "$dc/tests.list"
  cp "$bin" "$dc/x0"
  strip "$dc/x0" "$dc"/tests/*
  ls "$dc/tests" | grep -q . || { echo "no kernel test executable was built" >&2; exit 1; }
  # Packed: about 70 MB of executables are about 16 MB of xz, well under what travels.
  tar -C "$dc" -cJf "$dc.tar.xz" x0 tests && rm -rf "$dc" && mkdir -p "$dc" && mv "$dc.tar.xz" "$dc/bundle.tar.xz"
  size=$(du -sb "$dc" | cut -f1)
  ((size < 60 * 1024 * 1024)) || { echo "$dc is $size bytes: over the device tool's limit" >&2; exit 1; }
  echo "$dc/bundle.tar.xz: $((size / 1024 / 1024)) MiB (x0 and the kernel tests)"
  exit
fi

name=x0-$VERSION-x86_64-linux-glibc$GLIBC
stage=target/dist/$name
rm -rf "$stage" && mkdir -p "$stage"
cp "$bin" README.md "$stage/"
cp -r slurm k8s containers "$stage/"
tar -C target/dist -czf "target/dist/$name.tar.gz" "$name"
(cd target/dist && sha256sum "$name.tar.gz" >"$name.tar.gz.sha256")
echo "target/dist/$name.tar.gz: $(du -h "$bin" | cut -f1) binary"
