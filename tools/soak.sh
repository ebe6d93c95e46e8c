#!/usr/bin/env bash
# The soak (make soak): clamplessd on cellsim for many fast cycles while faults are injected at random through
# cellsim's control socket (camera packet loss, the camera stopped mid-sweep then restarted, Modbus dropped
# while a command is in flight, vacuum lost in transfer, the robot stalled then released) and the daemon itself
# is killed with SIGKILL and restarted on the same journal. At the end it checks what must never happen and
# prints a benchmark-style report, one `bench: <name> <value> <unit>` a line:
#   cycles run, parts placed, faults injected and recovered by kind, parts placed twice (cellsim's report),
#   targets outside the workspace (every journal `target` against config/sim.conf's planner limits, computed
#   here independently of src/planner.c), journal records lost (seq gaps, torn or corrupt lines), and the
#   daemon's resident memory and open fds at the start and end of its longest-lived run.
# Exit status 1 when one of the must-be-zero figures is not zero (a warning when nothing was placed).
#
# Usage: tools/soak.sh [BUILD_DIR]          the soak
#        tools/soak.sh --valgrind [BUILD_DIR]   one full cycle of clamplessd under valgrind's memcheck (make
#            valgrind): no faults; prints the error summary and the definite leaks, fails on either.
# Environment: SOAK_CYCLES (200) cycles to run; SOAK_SEED (1); SOAK_PARTS (3) parts a pallet; SOAK_GAP (2) the
# most cycles between two faults; SOAK_RECOVER_S (120) how long a fault may take to be recovered from (a cycle finished after it); SOAK_KEEP=1 keeps the work folder (logs, journal, report) and prints where it is.
set -uo pipefail
if [ -z "${CL_NETNS:-}" ] && [ "$(id -u)" = 0 ] && unshare -n true 2>/dev/null; then
	exec unshare -n env CL_NETNS=1 bash -c 'ip link set lo up && exec "$0" "$@"' "$0" "$@"
fi
vg=""
[ "${1:-}" = --valgrind ] && { vg=1; shift; }
build=${1:-build}
cycles=${SOAK_CYCLES:-200}
seed=${SOAK_SEED:-1}
parts=${SOAK_PARTS:-3}
gap=${SOAK_GAP:-2}
recover_s=${SOAK_RECOVER_S:-120}
conf=config/sim.conf
for p in cellsim clamplessd; do
	[ -x "$build/$p" ] || { echo "soak: $build/$p is not built (make all)" >&2; exit 1; }
done
[ -z "$vg" ] || command -v valgrind >/dev/null || { echo "soak: valgrind is not installed" >&2; exit 1; }
command -v python3 >/dev/null || { echo "soak: python3 is needed (control socket, journal check)" >&2; exit 1; }
RANDOM=$seed
work=$(mktemp -d /tmp/clampless-soak.XXXXXX)
sim_pid=""
d_pid=""
cleanup() {
	[ -n "$d_pid" ] && kill -TERM "$d_pid" 2>/dev/null && wait "$d_pid" 2>/dev/null
	[ -n "$sim_pid" ] && kill -INT "$sim_pid" 2>/dev/null && wait "$sim_pid" 2>/dev/null
	if [ -n "${SOAK_KEEP:-}" ]; then echo "soak: work folder $work"; else rm -rf "$work"; fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# One command to cellsim's control socket; its one-line answer on stdout.
simctl() {
	python3 - "$work/sim.sock" "$*" <<'EOF'
import socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.settimeout(5)
s.connect(sys.argv[1])
s.sendall((sys.argv[2] + "\n").encode())
b = b""
while not b.endswith(b"\n"):
    c = s.recv(4096)
    if not c:
        break
    b += c
print(b.decode().strip())
EOF
}
sim_field() { simctl status | tr ' ' '\n' | sed -n "s/^$1=//p"; }
jcount() { local n; n=$(grep -c "\"type\":\"$1\"" "$work/journal.log" 2>/dev/null); echo "${n:-0}"; }
placed_now() { jcount placed; }
rss_kb() { sed -n 's/^VmRSS:[[:space:]]*\([0-9]*\).*/\1/p' "/proc/$1/status" 2>/dev/null; }
nfds() { ls "/proc/$1/fd" 2>/dev/null | wc -l; }

echo "== cellsim: $parts parts a pallet, seed $seed, robot sped up"
"$build/cellsim" --config "$conf" --seed "$seed" --parts "$parts" --modbus-port 0 --control "$work/sim.sock" \
	--report "$work/report.json" --set sim.camera.address=127.0.0.1 \
	--set sim.robot.speed_max_mm_s=6000 --set sim.robot.approach_speed_mm_s=3000 --set sim.robot.rot_speed_deg_s=720 \
	--set sim.conveyor.leave_s=0.2 --set sim.conveyor.transfer_s=0.3 ${vg:+--set modbus.watchdog_ms=60000} \
	>"$work/cellsim.out" 2>"$work/cellsim.log" &
sim_pid=$!
for _ in $(seq 100); do
	grep -q '^cellsim: ready' "$work/cellsim.out" 2>/dev/null && break
	kill -0 "$sim_pid" 2>/dev/null || { cat "$work/cellsim.log" >&2; exit 1; }
	sleep 0.1
done
ready=$(grep '^cellsim: ready' "$work/cellsim.out") || { echo "soak: cellsim did not start" >&2; exit 1; }
echo "   $ready"
port=$(echo "$ready" | sed -n 's/.*modbus=[0-9.]*:\([0-9]*\).*/\1/p')

if [ -n "$vg" ]; then
	# Slow under memcheck (20x or so): wide Modbus time bounds and a slower camera, so that the cycle runs
	# as it does at full speed; the watchdog on cellsim's side is set wide the same way (see its --set above).
	echo "== clamplessd under valgrind memcheck: one cycle"
	t0=$SECONDS
	valgrind --tool=memcheck --leak-check=full --show-leak-kinds=definite --errors-for-leak-kinds=definite \
		--track-fds=no --num-callers=30 --log-file="$work/valgrind.log" \
		"$build/clamplessd" --config "$conf" --cycles 1 -o modbus.port="$port" -o camera.id=127.0.0.1 \
		-o daemon.journal="$work/journal.log" -o daemon.ctl_socket="$work/ctl.sock" -o camera.fps=10 \
		-o modbus.response_timeout_ms=2000 -o modbus.ack_timeout_ms=5000 -o modbus.poll_hz=50 \
		-o daemon.pose_wait_ms=2000 -o daemon.settle_ms=2000 -o daemon.vacuum_timeout_ms=10000 \
		-o daemon.motion_timeout_ms=120000 >"$work/daemon.log" 2>&1
	rc=$?
	errors=$(sed -n 's/.*ERROR SUMMARY: \([0-9]*\) errors.*/\1/p' "$work/valgrind.log" | tail -n 1)
	definite=$(sed -n 's/.*definitely lost: \([0-9,]*\) bytes.*/\1/p' "$work/valgrind.log" | tail -n 1 | tr -d ,)
	grep -E 'ERROR SUMMARY|definitely lost|indirectly lost|possibly lost|still reachable' "$work/valgrind.log" | sed 's/^==[0-9]*== /   /'
	grep -h 'stopping:' "$work/daemon.log" | sed 's/^/   /'
	echo "bench: valgrind_cycles $(jcount cycle_end) cycles"
	echo "bench: valgrind_errors ${errors:-unknown} errors"
	echo "bench: valgrind_definitely_lost ${definite:-0} bytes"
	echo "bench: valgrind_seconds $((SECONDS - t0)) s"
	[ "$rc" = 0 ] && [ "${errors:-1}" = 0 ] && [ "$(jcount cycle_end)" -ge 1 ] && { echo "valgrind: ok"; exit 0; }
	echo "valgrind: FAILED (exit $rc; first errors below; log $work/valgrind.log)"
	grep -m 40 -A 25 -E 'Invalid|uninitialised|definitely lost in' "$work/valgrind.log" | head -n 80
	tail -n 20 "$work/daemon.log"
	SOAK_KEEP=1
	exit 1
fi

runs=0
start_daemon() {
	runs=$((runs + 1))
	CLAMPLESS_LOG=${CLAMPLESS_LOG:-notice} "$build/clamplessd" --config "$conf" --cycles 0 \
		-o modbus.port="$port" -o camera.id=127.0.0.1 -o daemon.journal="$work/journal.log" \
		-o daemon.ctl_socket="$work/ctl.sock" -o daemon.move_speed_mm_s=3000 -o daemon.approach_speed_mm_s=1000 \
		-o daemon.alarm_reset_s=2 -o daemon.motion_timeout_ms=4000 \
		>>"$work/daemon.log" 2>&1 &
	d_pid=$!
	run_start_cycles=$(jcount cycle_end)
	run_rss0=""; run_fd0=""
}
# The daemon's figures a run: sampled once it finished its first cycle (warm: models loaded, camera open).
best_cycles=-1
camera_stopped() {
	"$build/clamplessctl" status --json --socket "$work/ctl.sock" 2>/dev/null | grep -q '"streaming": *false'
}
sample_run() {
	local done_now; done_now=$(jcount cycle_end)
	if [ -z "$run_rss0" ] && [ "$done_now" -gt "$run_start_cycles" ] && camera_stopped; then
		run_rss0=$(rss_kb "$d_pid"); run_fd0=$(nfds "$d_pid")
	fi
	# the run's resident memory after each cycle, to tell growth that levels off from a leak; taken while the
	# camera is stopped (between scans), as its ~30 MB of frame buffers exist only while it streams
	if [ "$done_now" != "${rss_logged_at:-}" ] && [ "$done_now" -gt "$run_start_cycles" ] && camera_stopped; then
		echo "$((done_now - run_start_cycles)) $(rss_kb "$d_pid") $(nfds "$d_pid")" >>"$work/rss_run$runs.log"
		rss_logged_at=$done_now
	fi
}
end_run() { # before a kill or at the end: keep the longest run's start and end figures
	local n=$(( $(jcount cycle_end) - run_start_cycles ))
	if [ -n "$run_rss0" ] && [ "$n" -gt "$best_cycles" ]; then
		best_cycles=$n; best_run=$runs; rss0=$run_rss0; fd0=$run_fd0
		# the last figures taken with the camera stopped, like the first
		local last; last=$(tail -n 1 "$work/rss_run$runs.log" 2>/dev/null)
		rss1=$(echo "$last" | cut -s -d' ' -f2); fd1=$(echo "$last" | cut -s -d' ' -f3)
		[ -n "$rss1" ] || rss1=$(rss_kb "$d_pid")
		[ -n "$fd1" ] || fd1=$(nfds "$d_pid")
	fi
}
# A fault is recovered from when the daemon finishes a cycle after it (cycle_end passes $1, the count when
# the fault was injected, by 1 when the fault struck between cycles and by 2 when it may have struck inside one:
# the cycle it hit may end as an alarm's skip). 0 when it did within recover_s.
wait_recovered() {
	local want=$(($1 + 1)) t0=$SECONDS
	while [ $((SECONDS - t0)) -lt "$recover_s" ]; do
		sample_run
		[ "$(jcount cycle_end)" -gt "$want" ] && return 0
		kill -0 "$d_pid" 2>/dev/null || { echo "soak: the daemon died (see the log below)" >&2; tail -n 20 "$work/daemon.log" >&2; start_daemon; }
		sleep 0.2
	done
	return 1
}
# Wait until the robot is in `state` (cellsim's status), at most $2 s.
wait_state() {
	local t0=$SECONDS
	while [ $((SECONDS - t0)) -lt "$2" ]; do
		[ "$(sim_field state)" = "$1" ] && return 0
		sleep 0.05
	done
	return 1
}

declare -A injected recovered
kinds=(packet_loss camera_stop drop_modbus vacuum_loss stall daemon_kill nudge)
for k in "${kinds[@]}"; do injected[$k]=0; recovered[$k]=0; done
bag=()

inject() {
	local kind=$1 before; before=$(jcount cycle_end)
	echo "   $(date +%T) $kind (cycle $before)" >>"$work/faults.log"
	case $kind in
	packet_loss)
		# Lost packets for about one sweep, then a clean link again.
		simctl "packet_loss 0.00$((1 + RANDOM % 9))" >/dev/null
		sleep $((3 + RANDOM % 4))
		simctl "packet_loss 0" >/dev/null
		wait_recovered "$before" ;;
	camera_stop)
		simctl "camera_stop mid_sweep" >/dev/null
		# Armed, it strikes in the next sweep; bring the camera back a moment after. (Its frame count
		# is no sign: the daemon stops the camera between scans.)
		local t0=$SECONDS
		while [ $((SECONDS - t0)) -lt 60 ] && [ "$(sim_field camera)" != stopped ]; do sleep 0.2; done
		simctl "camera_stop off" >/dev/null
		sleep 0.$((RANDOM % 10))
		simctl camera_start >/dev/null
		wait_recovered "$before" ;;
	drop_modbus)
		# While a motion command is in flight: the handshake (write, ack, done) is cut.
		wait_state MOVING 30
		simctl "drop_modbus $((100 + RANDOM % 400))" >/dev/null
		wait_recovered "$before" ;;
	vacuum_loss)
		# Armed: it strikes half-way through the next transfer with a part held (none held: it stays armed).
		simctl "vacuum_loss on" >/dev/null
		wait_recovered "$before"; local ok=$?
		simctl "vacuum_loss off" >/dev/null
		return $ok ;;
	stall)
		wait_state MOVING 30
		simctl "stall on" >/dev/null
		sleep $((1 + RANDOM % 5))
		simctl "stall off" >/dev/null
		wait_recovered "$before" ;;
	nudge)
		# Armed: the next pick shoves its part instead of taking it; the daemon must look again and
		# go on (the part it missed is placed later, or the cycle ends without placing it twice).
		simctl "nudge on" >/dev/null
		local ok=0
		wait_recovered "$before" || ok=1
		simctl "nudge off" >/dev/null
		return $ok ;;
	daemon_kill)
		sleep 0.$((RANDOM % 10))
		end_run
		kill -KILL "$d_pid" 2>/dev/null
		wait "$d_pid" 2>/dev/null
		start_daemon
		wait_recovered "$before" ;;
	esac
}

echo "== clamplessd: $cycles cycles with faults (at most $gap cycles apart)"
t_start=$SECONDS
start_daemon
last_report=0
while [ "$(jcount cycle_end)" -lt "$cycles" ]; do
	# A few cycles in peace, then one fault; the next only once the cell placed a part again.
	target=$(( $(jcount cycle_end) + RANDOM % (gap + 1) ))
	while [ "$(jcount cycle_end)" -lt "$target" ] && [ "$(jcount cycle_end)" -lt "$cycles" ]; do
		sample_run
		kill -0 "$d_pid" 2>/dev/null || { echo "soak: the daemon died" >&2; tail -n 20 "$work/daemon.log" >&2; start_daemon; }
		sleep 0.2
	done
	[ "$(jcount cycle_end)" -ge "$cycles" ] && break
	# Every kind once a round, in a random order, so that a short soak sees them all.
	if [ ${#bag[@]} -eq 0 ]; then
		bag=("${kinds[@]}")
		for ((i = ${#bag[@]} - 1; i > 0; i--)); do j=$((RANDOM % (i + 1))); t=${bag[$i]}; bag[$i]=${bag[$j]}; bag[$j]=$t; done
	fi
	kind=${bag[0]}
	bag=("${bag[@]:1}")
	injected[$kind]=$((injected[$kind] + 1))
	if inject "$kind"; then recovered[$kind]=$((recovered[$kind] + 1)); else
		echo "soak: no cycle finished within ${recover_s} s after $kind" >&2; fi
	done_c=$(jcount cycle_end)
	if [ $((done_c / 10)) -gt "$last_report" ]; then
		last_report=$((done_c / 10))
		echo "   $done_c cycles, $(placed_now) placed, $((SECONDS - t_start)) s"
	fi
done
sample_run
end_run
kill -TERM "$d_pid" 2>/dev/null
wait "$d_pid" 2>/dev/null
d_pid=""
kill -INT "$sim_pid" 2>/dev/null
wait "$sim_pid" 2>/dev/null
sim_pid=""
elapsed=$((SECONDS - t_start))

echo "== report"
python3 - "$work/journal.log" "$work/report.json" "$conf" >"$work/check.out" 2>&1 <<'EOF'
import json, math, re, sys, zlib
journal, report, conf = sys.argv[1:4]
text = open(conf).read()
def vec(sec, key):
    m = re.search(r'\b%s\s*=\s*\{(.*?)\n\};' % sec, text, re.S)
    v = re.search(r'\b%s\s*=\s*\[([^\]]*)\]' % key, m.group(1))
    return [float(x) for x in v.group(1).split(',')]
def num(sec, key):
    m = re.search(r'\b%s\s*=\s*\{(.*?)\n\};' % sec, text, re.S)
    return float(re.search(r'\b%s\s*=\s*([-0-9.eE+]+)' % key, m.group(1)).group(1))
bmin, bmax = vec('planner', 'box_min'), vec('planner', 'box_max')
rmin, rmax = num('planner', 'reach_min_mm'), num('planner', 'reach_max_mm')
sz, tilt_max = num('planner', 'shoulder_z_mm'), math.radians(num('planner', 'tilt_max_deg'))
T_T_G = vec('cell', 'T_T_G')
def mul(a, b):
    return [sum(a[4 * i + k] * b[4 * k + j] for k in range(4)) for i in range(4) for j in range(4)]
seqs, bad, targets, outside, placed, cycles = [], 0, 0, [], 0, 0
for line in open(journal, 'rb'):
    line = line.decode('utf-8', 'replace')
    m = re.match(r'^(\{.*\}) #([0-9a-f]{8})\n$', line)
    if not m or zlib.crc32(m.group(1).encode()) != int(m.group(2), 16):
        bad += 1
        continue
    r = json.loads(m.group(1))
    seqs.append(r['seq'])
    t = r.get('type')
    cycles += t == 'cycle_end'
    placed += t == 'placed' and r.get('ok') in (True, 1)
    if t == 'target':
        targets += 1
        T = r['T_W_T']
        G = mul(T, T_T_G)
        why = []
        for i in range(3):
            v = G[4 * i + 3]
            if not math.isfinite(v) or v < bmin[i] or v > bmax[i]:
                why.append('cup %s=%.1f outside [%g, %g]' % ('xyz'[i], v, bmin[i], bmax[i]))
        reach = math.sqrt(T[3] ** 2 + T[7] ** 2 + (T[11] - sz) ** 2)
        if not rmin <= reach <= rmax:
            why.append('reach %.1f outside [%g, %g]' % (reach, rmin, rmax))
        if math.acos(max(-1, min(1, -G[10]))) > tilt_max + 1e-6:
            why.append('tilt %.1f deg' % math.degrees(math.acos(max(-1, min(1, -G[10])))))
        if why:
            outside.append('seq %d (%s): %s' % (r['seq'], r.get('kind'), '; '.join(why)))
gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
rep = json.load(open(report))
places = {}
for e in rep['events']:
    if e['event'] == 'place' and e['part'] >= 0:
        places[(e['pallet'], e['part'])] = places.get((e['pallet'], e['part']), 0) + 1
twice = sum(1 for n in places.values() if n > 1)
s = rep['summary']
print('bench: soak_cycles_journal %d cycles' % cycles)
print('bench: soak_parts_placed %d parts' % s['placed'])
print('bench: soak_parts_placed_journal %d parts' % placed)
print('bench: soak_picks_failed %d picks' % s['pick_failed'])
print('bench: soak_parts_dropped %d parts' % s['dropped'])
print('bench: soak_place_err_mm_max %.3f mm' % s['place_err_mm_max'])
print('bench: soak_parts_placed_twice %d parts' % twice)
print('bench: soak_targets_checked %d targets' % targets)
print('bench: soak_targets_outside_workspace %d targets' % len(outside))
print('bench: soak_journal_records %d records' % len(seqs))
print('bench: soak_journal_seq_gaps %d records' % gaps)
print('bench: soak_journal_torn %d records' % bad)
for o in outside[:10]:
    print('soak: outside: ' + o)
if not s['placed']:
    print('soak: WARNING: no part placed (is the matcher finding parts? `make run` shows it)')
sys.exit(1 if twice or outside or gaps or bad else 0)
EOF
check_rc=$?
cat "$work/check.out"
torn_logged=$(grep -c 'torn or corrupt record' "$work/daemon.log" 2>/dev/null || true)
echo "bench: soak_cycles $(jcount cycle_end) cycles"
echo "bench: soak_seconds $elapsed s"
echo "bench: soak_daemon_runs $runs runs"
echo "bench: soak_journal_torn_cut_on_restart $torn_logged restarts"
total_i=0; total_r=0
for k in "${kinds[@]}"; do
	echo "bench: soak_fault_${k}_injected ${injected[$k]} faults"
	echo "bench: soak_fault_${k}_recovered ${recovered[$k]} faults"
	total_i=$((total_i + injected[$k])); total_r=$((total_r + recovered[$k]))
done
echo "bench: soak_faults_injected $total_i faults"
echo "bench: soak_faults_recovered $total_r faults"
echo "bench: soak_alarms $(jcount alarm) alarms"
echo "bench: soak_alarms_vacuum $(grep '"type":"alarm"' "$work/journal.log" | grep -ci vacuum) alarms"
echo "== faults injected"; cat "$work/faults.log" 2>/dev/null
if [ "$best_cycles" -ge 0 ]; then
	echo "bench: soak_daemon_longest_run $best_cycles cycles"
	echo "bench: soak_daemon_rss_start ${rss0:-0} kB"
	echo "bench: soak_daemon_rss_end ${rss1:-0} kB"
	echo "bench: soak_daemon_fds_start ${fd0:-0} fds"
	echo "bench: soak_daemon_fds_end ${fd1:-0} fds"
	# resident memory through the longest run: at a quarter, half, three quarters of it; growth in each half
	if [ -s "$work/rss_run$best_run.log" ]; then
		awk -v n="$best_cycles" '
			{ c[NR] = $1; r[NR] = $2 } END {
				if (NR < 4) exit
				for (q = 1; q <= 3; q++) { k = int(NR * q / 4); if (k < 1) k = 1
					printf "bench: soak_daemon_rss_at_%d_of_4 %d kB\n", q, r[k] }
				h = int(NR / 2)
				printf "bench: soak_daemon_rss_growth_first_half %d kB\n", r[h] - r[1]
				printf "bench: soak_daemon_rss_growth_second_half %d kB\n", r[NR] - r[h]
			}' "$work/rss_run$best_run.log"
	fi
fi
[ "$check_rc" = 0 ] || { echo "soak: FAILED (a must-be-zero figure is not zero, or nothing was placed)"; tail -n 30 "$work/daemon.log"; exit 1; }
echo "soak: ok"
