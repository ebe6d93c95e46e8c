#!/usr/bin/env bash
# The extraction demo (make demo-extract): render a synthetic 1600x1200 laser-stripe frame with a known centre in every column
# (tilted and bowed, noise, uneven ambient light, a glint brighter than the line, a weaker reflection, a
# shadow), extract the line with clamplessctl, and print what was found against the truth.
# Usage: tools/demo_extract.sh [BUILD_DIR]
set -euo pipefail
build=${1:-build}
ctl="$build/clamplessctl"
[ -x "$ctl" ] || { echo "run.sh: $ctl not built (make all)" >&2; exit 1; }
work=$(mktemp -d /tmp/clampless-run.XXXXXX)
trap 'rm -rf "$work"' EXIT

echo "== synthetic frame: 1600x1200, stripe sigma 2 px (FWHM 4.7), peak 200, noise 2 counts + shot noise,"
echo "   ambient 5..90 counts, a glint 1.3x the line over columns 300-499, a reflection 0.5x over 900-1099,"
echo "   a shadow (no line) over columns 1300-1379"
"$ctl" stripe "$work/frame.png" --truth "$work/truth.csv" --width 1600 --height 1200 \
	--v0 610.37 --slope 0.09 --curvature 4e-5 --sigma 2 --peak 200 --noise 2 --shot 0.05 \
	--ambient 5 --ambient-gu 0.03 --ambient-gv 0.03 \
	--reflection 80:1.3:300:500 --reflection -45:0.5:900:1100 --gap 1300:1380 --seed 7

echo "== clamplessctl extract $work/frame.png --repeat 200 (median time of 200 runs, one core)"
"$ctl" extract "$work/frame.png" --out "$work/line.csv" --repeat 200 2>&1 | sed "s/^/   /"

# Join truth and result by column; the extractor's "row" is empty where it found no line.
awk -F, '
	FNR == 1 { next }
	FILENAME == ARGV[1] { truth[$1] = $2; next }
	{
		t = truth[$1]; n++
		if (t == "") { if ($2 != "") false_lines++; else empty_ok++; gaps++; next }
		lines++
		if ($2 == "") { missed++; next }
		d = $2 - t; if (d < 0) d = -d
		ss += d * d; if (d > mx) mx = d; found++
		if (d > 0.25) wrong++
		q += $5
	}
	END {
		printf "== result: %d columns; truth has a line in %d, none in %d\n", n, lines, gaps
		printf "   found %d of %d (missed %d), false lines in the shadow %d of %d\n", found, lines, missed, false_lines, gaps
		printf "   error vs truth: rms %.4f px, max %.4f px; %d columns off by more than 0.25 px\n", sqrt(ss / found), mx, wrong
		printf "   mean quality %.0f / 255\n", q / found
		ok = (missed == 0 && false_lines == 0 && wrong == 0 && sqrt(ss / found) < 0.05)
		printf "== %s\n", ok ? "OK: every line column found, none invented, sub-pixel error within 0.05 px rms" : "NOT OK"
		exit ok ? 0 : 1
	}' "$work/truth.csv" "$work/line.csv"
echo "   first lines of the CSV:"
head -4 "$work/line.csv" | sed 's/^/     /'
