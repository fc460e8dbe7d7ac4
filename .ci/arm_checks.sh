#!/usr/bin/env bash
# ARM (Jetson) checks, for .ci/run: as root on an x86-64 (or arm64) Debian machine.
#   1. jetson/check_wheels.sh  numpy/onnxruntime/scipy resolve as aarch64 wheels (image, JetPack 5/6)
#   2. jetson/qemu_smoke.sh    the installed project predicts on aarch64 under qemu, agreeing
#                              with x86 (cached arm64 tree in /var/cache/pishgu-edge-arm64)
# Both run at once (one waits on the network, the other on the CPU), each under `timeout`.
# With the tree cached this takes about a minute; a cold cache builds the tree first (5 to 15
# minutes on 2 cores), within PISHGU_ARM_SMOKE_TIMEOUT.
#
# Prints one PASS/FAIL line per check and a closing "arm_checks: N passed, N failed";
# exits non-zero when a check failed. PISHGU_ARM_SKIP=1 skips everything (prints SKIP).
set -uo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 2
WHEELS_TIMEOUT=${PISHGU_ARM_WHEELS_TIMEOUT:-300}
SMOKE_TIMEOUT=${PISHGU_ARM_SMOKE_TIMEOUT:-2400}
T0=$SECONDS

if [[ ${PISHGU_ARM_SKIP:-0} == 1 ]]; then
  echo "SKIP arm_checks (PISHGU_ARM_SKIP=1)"
  exit 0
fi
if [[ $(id -u) != 0 ]]; then
  echo "FAIL arm_checks: must run as root (qemu_smoke mounts binfmt_misc and chroots);" \
       "PISHGU_ARM_SKIP=1 skips"
  exit 1
fi

LOGS=$(mktemp -d)
trap 'rm -rf "$LOGS"' EXIT

echo "== arm_checks: check_wheels (timeout ${WHEELS_TIMEOUT}s) in the background"
t_w=$SECONDS
{
  timeout -k 10 "$WHEELS_TIMEOUT" bash jetson/check_wheels.sh >"$LOGS/wheels.log" 2>&1
  rc=$?
  echo "$((SECONDS - t_w))" >"$LOGS/wheels.seconds"
  exit "$rc"
} &
WPID=$!

echo "== arm_checks: qemu_smoke (timeout ${SMOKE_TIMEOUT}s)"
t_s=$SECONDS
# TERM first (the script's trap unmounts and unregisters); KILL 60 s later if it hangs.
timeout -k 60 "$SMOKE_TIMEOUT" bash jetson/qemu_smoke.sh
src=$?
d_s=$((SECONDS - t_s))
if ((src == 137)); then  # killed before its trap ran: undo what it left behind
  bash jetson/qemu_smoke.sh --cleanup || true
fi

wait "$WPID"
wrc=$?
d_w=$(cat "$LOGS/wheels.seconds" 2>/dev/null || echo "$((SECONDS - t_w))")
echo "== arm_checks: check_wheels output"
cat "$LOGS/wheels.log"

passed=0
failed=0
report() {  # NAME RC SECONDS TIMEOUT
  if (($2 == 0)); then
    echo "PASS arm: $1 (${3}s)"
    passed=$((passed + 1))
  elif (($2 == 124 || $2 == 137)); then
    echo "FAIL arm: $1 timed out after ${4}s"
    failed=$((failed + 1))
  else
    echo "FAIL arm: $1 (exit $2, ${3}s)"
    failed=$((failed + 1))
  fi
}
report check_wheels "$wrc" "$d_w" "$WHEELS_TIMEOUT"
report qemu_smoke "$src" "$d_s" "$SMOKE_TIMEOUT"
echo "arm_checks: $passed passed, $failed failed ($((SECONDS - T0))s)"
((failed == 0))
