#!/usr/bin/env bash
# The PoCL wheel's LLVM 14 compiles nothing for a CPU newer than it knows
# (an AMD Zen 5: "unknown target CPU 'generic'"). Where no OpenCL CPU device
# of the venv's pyopencl builds a kernel, and this is root with apt, install
# Debian's PoCL (LLVM 15); the miniapp then picks the PoCL that compiles
# (miniapp/device.py pick_device). Run after the venv's install.
set -uo pipefail
cd "$(dirname "$0")/.."
probe() {
    .venv/bin/python -c '
import sys, pyopencl as cl
from miniapp.device import compile_error, list_devices
cpus = [(k, d) for k, d in list_devices() if d.type & cl.device_type.CPU]
ok = [k for k, d in cpus if compile_error(d) is None]
for k, d in cpus:
    print(f"pocl.sh: {k} {d.platform.version.strip()}:", "compiles" if k in ok else "compiles nothing")
sys.exit(0 if ok else 1)'
}
probe && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "pocl.sh: no OpenCL CPU device compiles here, and this is not root with apt: install a PoCL built with a newer LLVM (README, Two commands)"
    exit 1
fi
echo "pocl.sh: no OpenCL CPU device compiles here: installing Debian's pocl-opencl-icd"
export DEBIAN_FRONTEND=noninteractive
apt-get update -q >/dev/null && apt-get install -y -q pocl-opencl-icd >/dev/null
probe
