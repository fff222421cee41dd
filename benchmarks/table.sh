#!/usr/bin/env bash
# Every row of the benchmark table (docs/benchmarks.md), in one run: each command's output is printed and kept
# in results/benchmarks/<name>.txt, with the load average before it. Run it on a quiet machine.
#
#     bash benchmarks/table.sh [python]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
OUT=results/benchmarks
mkdir -p "$OUT"

row() {
    local name=$1; shift
    local tmp="$OUT/.$name.txt.tmp"
    {
        echo "\$ $PY $*"
        echo "# $(date -u +%Y-%m-%dT%H:%M:%SZ), load average $(cut -d' ' -f1-3 /proc/loadavg)"
        "$PY" "$@"
    } 2>&1 | tee "$tmp"
    mv "$tmp" "$OUT/$name.txt"
}

row shading benchmarks/bench_shading.py --repeats 20 --json "$OUT/shading.json"
row render benchmarks/bench_render.py --json "$OUT/render.json"
row contours_4096 benchmarks/bench_contours.py --sizes 4096 --no-ms
row contours_1024 benchmarks/bench_contours.py --quick
row squares_4096_f32 benchmarks/bench_contours.py --only-ms --sizes 4096 --dtype float32
row squares_4096_f64 benchmarks/bench_contours.py --only-ms --no-dense --sizes 4096 --dtype float64
row squares_1024_f32 benchmarks/bench_contours.py --only-ms --sizes 1024 --dtype float32
row cubes_host benchmarks/bench_isosurface.py --only speed --reps 5
row cubes_static benchmarks/bench_isosurface.py --only static --reps 3
row fit_solvers benchmarks/bench_fit.py --solvers
row fit_step benchmarks/bench_fit.py --step
