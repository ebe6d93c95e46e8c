#!/usr/bin/env bash
# The main job (make run): the simulated cell. Starts cellsim (a GigE Vision camera and a Modbus robot on
# loopback) and clamplessd on config/sim.conf, runs a few cycles on random pallets, and prints for each cycle
# the parts found and placed, their place errors against cellsim's truth, and where the time went; then stops
# both cleanly.   Usage: tools/run.sh [BUILD_DIR]   (CYCLES=3 SEED=1 PARTS=6 in the environment; DAEMON_OPTS,
# and JOURNAL_OUT / REPORT_OUT to keep the journal and cellsim's report)
set -euo pipefail
# As root, run in a network namespace of our own (its own loopback): the GigE Vision port and Modbus port of
# this simulated cell cannot collide with another cellsim or camera on this machine.
if [ -z "${CL_NETNS:-}" ] && [ "$(id -u)" = 0 ] && unshare -n true 2>/dev/null; then
	exec unshare -n env CL_NETNS=1 bash -c 'ip link set lo up && exec "$0" "$@"' "$0" "$@"
fi
build=${1:-build}
cycles=${CYCLES:-3}
seed=${SEED:-1}
parts=${PARTS:-6}
for p in cellsim clamplessd clamplessctl; do
	[ -x "$build/$p" ] || { echo "run.sh: $build/$p is not built (make all)" >&2; exit 1; }
done
work=$(mktemp -d /tmp/clampless-run.XXXXXX)
sim_pid=""
cleanup() {
	[ -n "$sim_pid" ] && kill -INT "$sim_pid" 2>/dev/null && wait "$sim_pid" 2>/dev/null || true
	rm -rf "$work"
}
trap cleanup EXIT

echo "== cellsim: $parts parts a pallet, seed $seed"
# The camera's address: an address of one of this machine's interfaces (GigE Vision control port 3956 on it).
cam_addr=${CAMERA_ADDRESS:-127.0.0.1}
"$build/cellsim" --config config/sim.conf --seed "$seed" --parts "$parts" --modbus-port 0 --set sim.camera.address="$cam_addr" \
	--truth "$work/truth.json" --report "$work/report.json" >"$work/cellsim.out" 2>"$work/cellsim.log" &
sim_pid=$!
for _ in $(seq 100); do
	grep -q '^cellsim: ready' "$work/cellsim.out" 2>/dev/null && break
	kill -0 "$sim_pid" 2>/dev/null || { cat "$work/cellsim.log" >&2; exit 1; }
	sleep 0.1
done
ready=$(grep '^cellsim: ready' "$work/cellsim.out") || { echo "run.sh: cellsim did not start" >&2; cat "$work/cellsim.log" >&2; exit 1; }
echo "   $ready"
port=$(echo "$ready" | sed -n 's/.*modbus=[0-9.]*:\([0-9]*\).*/\1/p')

echo "== clamplessd: $cycles cycles"
CLAMPLESS_LOG=${CLAMPLESS_LOG:-notice} "$build/clamplessd" --config config/sim.conf --cycles "$cycles" \
	-o modbus.port="$port" -o camera.id="$cam_addr" -o daemon.journal="$work/journal.log" -o daemon.ctl_socket="$work/ctl.sock" \
	${DAEMON_OPTS:-} 2>&1 | sed 's/^/   /'
rc=${PIPESTATUS[0]}

kill -INT "$sim_pid" 2>/dev/null || true
wait "$sim_pid" 2>/dev/null || true
sim_pid=""
echo "== cellsim's account (the truth)"
sed 's/^/   /' "$work/cellsim.out" | grep -v 'cellsim: ready' || true
[ -z "${JOURNAL_OUT:-}" ] || cp "$work/journal.log" "$JOURNAL_OUT"
[ -z "${REPORT_OUT:-}" ] || cp "$work/report.json" "$REPORT_OUT"
echo "== the journal: cycles"
"$build/clamplessctl" log --journal "$work/journal.log" 2>&1 | sed 's/^/   /' || true
exit "$rc"
