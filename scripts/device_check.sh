#!/usr/bin/env bash
# The GPU checks for a machine with a real GPU (issue 6's benchmark), as one short script.
# Build here first (`cargo build --release --bin gpu_bench --bin isph`), then on the GPU
# machine run `bash scripts/device_check.sh [OUT_DIR]` with target/release/isph and
# target/release/gpu_bench carried along (about 33 MB).
# It prints the adapter, runs the dam-break backend comparison at a/50 and the gpu_bench
# report (1M, 4M and the largest count that fits; every SpMV layout's product is timed, and
# SPMV=csr|sell|vector picks the solve's), and writes everything to OUT_DIR.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-out/device_check}}"
mkdir -p "$out"
bin=target/release
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
command -v nvidia-smi >/dev/null && nvidia-smi | tee "$out/nvidia-smi.txt"
# 1. Correctness on the real device: a/50 dam break on both backends (about a minute).
"$bin/isph" run assets/cases/dam_break_2d.ron --backend gpu --out "$out/dam_break_gpu" \
    --no-vtk --no-pictures --no-rrd 2>&1 | tail -3 | tee "$out/dam_break_gpu.txt"
"$bin/isph" run assets/cases/dam_break_2d.ron --backend cpu --out "$out/dam_break_cpu" \
    --no-vtk --no-pictures --no-rrd 2>&1 | tail -3 | tee "$out/dam_break_cpu.txt"
# 2. The benchmark report (per-stage time, us/particle-step, device memory per particle).
timeout "${BENCH_TIMEOUT_S:-420}" "$bin/gpu_bench" --particles "${PARTICLES:-1e6,4e6,max}" \
    --steps "${STEPS:-3}" --warmup 1 --spmv "${SPMV:-csr}" 2>&1 | tee "$out/gpu_bench.txt"
