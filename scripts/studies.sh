#!/usr/bin/env bash
# Rerun every shipped study and copy its chart and table into docs/ (about 2.7 hours on
# 2 cores; the Taylor-Green 200^2 runs of its four series and the dam break a/100 runs are
# most of it).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release
for s in solver_tolerance dam_break_tolerance stability_hydrostatic stability_dam_break dam_break_resolution taylor_green_convergence; do
  ./target/release/isph study "assets/studies/$s.ron" --out "out/study_$s"
  cp "out/study_$s/study.svg" "docs/study_$s.svg"
  cp "out/study_$s/study.csv" "docs/study_$s.csv"
done
