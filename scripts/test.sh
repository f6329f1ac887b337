#!/usr/bin/env bash
# The project's test command: on a fresh machine with only the Rust toolchain it needs no
# other set-up (no GPU code is tested yet). Heavy physics tests run in the optimised
# `ci-test` profile.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --profile ci-test --workspace "$@"
