#!/usr/bin/env bash
# The GPU checks of a real card in one short run, on a machine without network
# or cargo (issue #24 item 4).
#
#   scripts/gpu_check.sh --prepare DIR   # here: build, then copy into DIR the release
#                                        # binary, the GPU test binaries (tests/gpu.rs,
#                                        # tests/verify.rs), the Vulkan loader and this script
#   DIR/gpu_check.sh [DIR]               # there: the GPU tests under ALLFOCUS_REQUIRE_GPU=1,
#                                        # `allfocus bench --backend all` at 512², 1024², 2048²,
#                                        # and one JSON summary on stdout
#
# The run needs nothing but DIR: LD_LIBRARY_PATH points at DIR/lib (the loader
# libvulkan.so.1), VK_DRIVER_FILES at the NVIDIA ICD where the machine has one
# and none is set. Logs and summary.json also go to $OUT when it is set (the
# device tool's folder). Binaries are stripped; DIR must stay under the
# device tool's 64 MiB carry limit (--prepare says how large it is).
set -euo pipefail

SIZES="${GPU_CHECK_SIZES:-512 1024 2048}"
MIN_TIME="${GPU_CHECK_MIN_TIME:-2}"
TESTS="gpu verify"

die() { echo "gpu_check: $*" >&2; exit 2; }

prepare() {
  local dir=$1 root
  root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
  cd "$root"
  mkdir -p "$dir/tests" "$dir/lib"
  dir=$(cd "$dir" && pwd)
  cargo build --release >&2
  local args=() t
  for t in $TESTS; do args+=(--test "$t"); done
  local exes
  # The test targets' executables (not the binary they build too).
  exes=$(cargo test --release --no-run --message-format=json "${args[@]}" |
    grep '"kind":\["test"\]' | grep -o '"executable":"[^"]*"' | sed 's/"executable":"\(.*\)"/\1/')
  [ -n "$exes" ] || die "cargo test --no-run listed no test binary"
  local target
  target=$(cargo metadata --format-version 1 --no-deps |
    grep -o '"target_directory":"[^"]*"' | sed 's/.*:"\(.*\)"/\1/')
  rm -f "$dir"/tests/*
  for e in $exes; do
    local name
    name=$(basename "$e" | sed 's/-[0-9a-f]*$//')
    cp "$e" "$dir/tests/$name"
  done
  cp "$target/release/allfocus" "$dir/allfocus"
  local loader
  loader=$(ldconfig -p | awk '/libvulkan\.so\.1 .*x86-64/ && !found {print $NF; found = 1}')
  [ -n "$loader" ] || die "no libvulkan.so.1 (x86-64) in ldconfig -p"
  cp -L "$loader" "$dir/lib/libvulkan.so.1"
  strip "$dir/allfocus" "$dir"/tests/* 2>/dev/null || echo "gpu_check: strip failed, binaries left as they are" >&2
  cp "${BASH_SOURCE[0]}" "$dir/gpu_check.sh"
  chmod +x "$dir/gpu_check.sh"
  # tests/verify.rs runs the binary at the path cargo baked in.
  {
    echo "BIN_PATH=$target/release/allfocus"
    echo "COMMIT=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)$(git diff --quiet 2>/dev/null || echo -dirty)"
  } >"$dir/manifest.env"
  local bytes
  bytes=$(du -sb "$dir" | cut -f1)
  echo "gpu_check: $dir holds $((bytes / 1024 / 1024)) MiB ($bytes bytes):" >&2
  ls -l "$dir" "$dir/tests" "$dir/lib" >&2
  if [ "$bytes" -gt $((64 * 1024 * 1024)) ]; then
    echo "gpu_check: over the device tool's 64 MiB carry limit: carry fewer test binaries" >&2
    exit 1
  fi
}

# A JSON string of $1.
json_str() {
  local s=${1//\\/\\\\}
  s=${s//\"/\\\"}
  s=${s//$'\n'/\\n}
  s=${s//$'\t'/ }
  printf '"%s"' "$s"
}

run_checks() {
  local dir
  dir=$(cd "${1:-$(dirname "${BASH_SOURCE[0]}")}" && pwd)
  [ -x "$dir/allfocus" ] || die "$dir has no allfocus binary: run --prepare DIR first"
  local out=${OUT:-$(mktemp -d)}
  mkdir -p "$out"
  export LD_LIBRARY_PATH="$dir/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  local icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
  if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$icd" ]; then
    export VK_DRIVER_FILES=$icd
  fi
  export ALLFOCUS_REQUIRE_GPU=1 RUST_BACKTRACE=1
  export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
  chmod 700 "$XDG_RUNTIME_DIR" 2>/dev/null || true
  local BIN_PATH="" COMMIT=unknown
  # shellcheck disable=SC1091
  [ -f "$dir/manifest.env" ] && . "$dir/manifest.env"
  if [ -n "$BIN_PATH" ] && [ ! -e "$BIN_PATH" ]; then
    mkdir -p "$(dirname "$BIN_PATH")" 2>/dev/null && ln -s "$dir/allfocus" "$BIN_PATH" 2>/dev/null ||
      echo "gpu_check: cannot place allfocus at $BIN_PATH: tests/verify.rs will fail" >&2
  fi

  # At most a handful of files in $OUT (the device tool returns 8): the
  # summary, one log per test binary, one for info and bench.
  local work blog=$out/bench.log
  work=$(mktemp -d)
  local info
  info=$("$dir/allfocus" info --json 2>>"$blog") || info='{"adapters":[]}'

  local tests_json="" t
  for t in "$dir"/tests/*; do
    local name log rc=0 passed failed
    name=$(basename "$t")
    log="$out/test_$name.log"
    (cd "$work" && timeout 300 "$t") >"$log" 2>&1 || rc=$?
    passed=$(grep -o '[0-9]* passed' "$log" | tail -1 | cut -d' ' -f1)
    failed=$(grep -o '[0-9]* failed' "$log" | tail -1 | cut -d' ' -f1)
    local failures
    failures=$(grep -E '^test .* FAILED$' "$log" | sed 's/^test \(.*\) \.\.\. FAILED$/\1/' | head -20 || true)
    tests_json+="${tests_json:+,}{\"binary\":$(json_str "$name"),\"rc\":$rc,\"passed\":${passed:-0},\"failed\":${failed:-0},\"failures\":$(json_str "$failures")}"
  done

  local bench_json="" size
  for size in $SIZES; do
    local b rc=0
    echo "== bench --size $size" >>"$blog"
    b=$(timeout 300 "$dir/allfocus" bench --backend all --size "$size" --min-time "$MIN_TIME" --json \
      2>>"$blog") || rc=$?
    [ -n "$b" ] || b=null
    bench_json+="${bench_json:+,}{\"size\":$size,\"rc\":$rc,\"result\":$b}"
  done

  local summary
  summary="{\"commit\":$(json_str "$COMMIT"),\"host\":$(json_str "$(uname -n)"),"
  summary+="\"vk_driver_files\":$(json_str "${VK_DRIVER_FILES:-}"),\"info\":$info,"
  summary+="\"tests\":[$tests_json],\"bench\":[$bench_json]}"
  printf '%s\n' "$summary" | tee "$out/summary.json"
}

case "${1:-}" in
  --prepare) [ -n "${2:-}" ] || die "--prepare DIR"; prepare "$2" ;;
  -h | --help) sed -n '2,17p' "${BASH_SOURCE[0]}" ;;
  *) run_checks "${1:-}" ;;
esac
