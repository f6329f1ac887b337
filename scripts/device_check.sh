#!/usr/bin/env bash
# The GPU checks for a machine with a real GPU (issue 6's benchmark), as one short script,
# in the order of what only a GPU can tell, so that a session cut short keeps the most:
#   1. the device kernels' tests on the real device (about a minute);
#   2. the gpu_bench report on the GPU with MGCG at 1 M, 4 M and the largest count that fits
#      (us per particle-step, per-stage time, device bytes per particle, the host-link bytes
#      per particle-step by stage, the host's own work by stage (what the device does not
#      shorten: the step's floor on that host), every SpMV layout's product time at each count but max, the
#      matrix-free product's, and the time to form the matrix on the device beside the CSR
#      upload's: what ranks gpu.operator);
#   3. the GPU with MGCG at 1 M with the pair stages (the corrector's gradient, the
#      viscosity, the shifting, the kernel-sum density, the PPE's pair terms, the
#      multigrid's level-1 product, the f64 refinement, which makes the host form the PPE
#      rows) on the host (`--stages host`: what those device stages save; `solve: set-up`
#      is the set-up per solve), then CG at 4 M (the
#      MGCG-against-CG ratio on the device);
#   4. the a/50 dam break on both backends (compare the front in the two probes.csv);
#   5. the CPU rows at 1 M, the same machine's baseline.
# With the default time limits the whole script stays under 10 minutes (one device call).
# Build here first:
#   cargo build --release --bin gpu_bench --bin isph
#   cargo test --release -p gpu --test device_kernels --no-run
#   cp "$(ls -t target/release/deps/device_kernels-* | grep -v '\.d$' | head -1)" \
#       target/release/device_kernels
# then on the GPU machine run `bash scripts/device_check.sh [OUT_DIR]` with
# target/release/{isph,gpu_bench,device_kernels} carried along (about 41 MB). Every part
# writes to OUT_DIR as it goes. Environment: PARTICLES, HOST_STAGES_PARTICLES, CG_PARTICLES
# and CPU_PARTICLES (the counts of parts 2, 3 and 5), STEPS, SPMV=csr|sell|vector (the
# solve's layout), OPERATOR=auto|assembled|matrix-free|device-assembled (the solve's
# particle operator; auto, the default, is device-assembled where the adapter can),
# STAGES=device|host (where parts 2 and 3's CG run compute the pair stages),
# REFINEMENT=device|host (where they take the solve's f64 refinement residual),
# and time limits per part: TEST_TIMEOUT_S, GPU_TIMEOUT_S, HOST_STAGES_TIMEOUT_S,
# CG_TIMEOUT_S, DAM_TIMEOUT_S, CPU_TIMEOUT_S.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-out/device_check}}"
mkdir -p "$out"
bin=target/release
steps="${STEPS:-3}"
spmv="${SPMV:-csr}"
operator="${OPERATOR:-auto}"
stages="${STAGES:-device}"
refinement="${REFINEMENT:-device}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
command -v nvidia-smi >/dev/null && nvidia-smi | tee "$out/nvidia-smi.txt"
# 1. The kernels against the CPU on random data, on this device (ISPH_REQUIRE_GPU: fail,
#    not skip, if the adapter is missing).
tests="$bin/device_kernels"
[ -x "$tests" ] || tests=$(ls -t "$bin"/deps/device_kernels-* 2>/dev/null | grep -v '\.d$' | head -1)
if [ -n "$tests" ]; then
    ISPH_REQUIRE_GPU=1 timeout "${TEST_TIMEOUT_S:-60}" "$tests" --test-threads 1 2>&1 \
        | tee "$out/device_kernels.txt"
else
    echo "no device_kernels test binary in $bin: part 1 skipped" | tee "$out/device_kernels.txt"
fi
# 2. MGCG on the GPU at the issue's counts and the largest that fits.
timeout "${GPU_TIMEOUT_S:-240}" "$bin/gpu_bench" --particles "${PARTICLES:-1e6,4e6,max}" \
    --backends gpu --solvers mgcg --steps "$steps" --warmup 1 --spmv "$spmv" \
    --operator "$operator" --stages "$stages" --refinement "$refinement" 2>&1 \
    | tee "$out/gpu_bench_gpu_mgcg.txt"
# 3. The device stages' saving at 1 M (compare forces and corrector with part 2's 1 M row),
#    then CG on the GPU at 4 M.
timeout "${HOST_STAGES_TIMEOUT_S:-45}" "$bin/gpu_bench" --particles "${HOST_STAGES_PARTICLES:-1e6}" --backends gpu \
    --solvers mgcg --steps "$steps" --warmup 1 --spmv "$spmv" --operator "$operator" \
    --stages host 2>&1 | tee "$out/gpu_bench_gpu_host_stages.txt"
timeout "${CG_TIMEOUT_S:-80}" "$bin/gpu_bench" --particles "${CG_PARTICLES:-4e6}" --backends gpu --solvers cg \
    --steps "$steps" --warmup 1 --spmv "$spmv" --operator "$operator" --stages "$stages" \
    --refinement "$refinement" 2>&1 | tee "$out/gpu_bench_gpu_cg.txt"
# 4. Correctness of a whole run on the real device: a/50 dam break on both backends.
for backend in gpu cpu; do
    timeout "${DAM_TIMEOUT_S:-50}" "$bin/isph" run assets/cases/dam_break_2d.ron \
        --backend "$backend" --out "$out/dam_break_$backend" --no-vtk --no-pictures --no-rrd \
        2>&1 | tail -3 | tee "$out/dam_break_$backend.txt"
done
# 5. The CPU baseline of the same machine.
timeout "${CPU_TIMEOUT_S:-60}" "$bin/gpu_bench" --particles "${CPU_PARTICLES:-1e6}" --backends cpu \
    --solvers mgcg,cg --steps "$steps" --warmup 1 2>&1 | tee "$out/gpu_bench_cpu.txt"
