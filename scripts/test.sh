#!/usr/bin/env bash
# The project's test command. On a fresh machine with only the Rust toolchain it installs
# what the GPU tests need (Mesa's software Vulkan driver, lavapipe, from Debian's packages)
# and then requires them to run: ISPH_REQUIRE_GPU makes a GPU test fail instead of skipping
# when no adapter is found. Heavy physics tests run in the optimised `ci-test` profile.
set -euo pipefail
cd "$(dirname "$0")/.."

# A driver manifest in either directory (one `ls` of both globs failed whenever one of
# them matched nothing, so an installed driver was installed again) and the loader.
have_vulkan_driver() {
    local f
    for f in /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json; do
        if [ -e "$f" ]; then
            # grep reads all of ldconfig's output: `grep -q` stops at the first match, and
            # under pipefail the SIGPIPE that ldconfig then takes failed the test now and then
            # (seen in one CI run of two, which installed the driver again).
            ldconfig -p 2>/dev/null | grep 'libvulkan\.so\.1' >/dev/null
            return
        fi
    done
    return 1
}

if ! have_vulkan_driver; then
    echo "test.sh: installing Mesa's software Vulkan driver (mesa-vulkan-drivers, libvulkan1)" >&2
    SUDO=""
    if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -qq >/dev/null || true
    $SUDO apt-get install -y -qq --no-install-recommends mesa-vulkan-drivers libvulkan1 >/dev/null
fi

# The GPU tests must run, not skip (unset ISPH_REQUIRE_GPU=0 to allow skipping).
if [ "${ISPH_REQUIRE_GPU:-1}" != 0 ]; then export ISPH_REQUIRE_GPU=1; else unset ISPH_REQUIRE_GPU; fi
# Mesa's WSI layer complains without one; the tests open no window.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
cargo test --profile ci-test --workspace "$@"
