#!/usr/bin/env bash
# The comparison table of the model card and the README: RR, RRE, RTE, IR and time per pair of
# SPEAL, its GeoTransformer ablation and the classical baseline (FPFH + RANSAC) on the test splits
# of the three synthetic settings (20 pairs each, seed 0), on the real 3DMatch pairs of
# ../shared/data/3dmatch and on the KITTI-size bench pair of ../shared/data/bench (18.5k points a
# cloud, the full size the engine's benchmarks register; KITTI's thresholds).
#
#   models/table.sh SPEAL.speal GEO.speal     reports into $OUT (JSON), the table on stdout
#
# Each figure comes from one command, printed before it runs; a model that refuses a setting
# (clouds at a scale it was not trained for) gets its error in the table instead of numbers.
# The models run with `--headings $HEADINGS` (default 1), and on `forest`, whose blocks lie in
# frames of any heading, with `--headings $FOREST_HEADINGS` (default 4: the LiDAR models learn
# relative headings within ±45°).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
OUT=${OUT:-$ROOT/target/table}
SPEAL=${SPEAL:-$ROOT/target/release/speal}
SHARED=${SHARED:-$ROOT/../shared}
[ $# -eq 2 ] || { sed -n '2,10p' "$0"; exit 2; }
models=("$1" "$2")
names=(SPEAL GeoTransformer)

mkdir -p "$OUT"
say() { echo "+ $*" >&2; "$@" >&2; }

datasets=()
for setting in kitti kitti-cs forest; do
    dir=$OUT/data/$setting
    [ -f "$dir/manifest.json" ] ||
        say "$SPEAL" synth --setting $setting --split test --pairs 20 --seed 0 -o "$dir"
    datasets+=("$setting")
done
# The real 3DMatch pairs as a speal-dataset/1 folder (15° / 0.3 m, the 3DMatch thresholds).
python3 - "$SHARED/data/3dmatch" "$OUT/data/3dmatch" <<'PY'
import json, os, sys
src, dst = sys.argv[1], sys.argv[2]
os.makedirs(dst, exist_ok=True)
pairs = json.load(open(f"{src}/pairs.json"))["pairs"]
rel = lambda f: os.path.relpath(os.path.join(src, f), dst)

def rigid(t):
    # The rotations are given to 9 digits: the nearest rotation (Newton's polar iteration
    # R <- (R + R^-T) / 2), so that the manifest's rigidity check holds.
    r = [row[:3] for row in t[:3]]
    for _ in range(20):
        c = [[r[(i + 1) % 3][(j + 1) % 3] * r[(i + 2) % 3][(j + 2) % 3]
              - r[(i + 1) % 3][(j + 2) % 3] * r[(i + 2) % 3][(j + 1) % 3] for j in range(3)]
             for i in range(3)]
        det = sum(r[0][j] * c[0][j] for j in range(3))
        r = [[(r[i][j] + c[i][j] / det) / 2 for j in range(3)] for i in range(3)]
    return [r[i] + [t[i][3]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]

rows = [{"id": p["name"], "ref": rel(p["target"]), "src": rel(p["source"]), "transform": rigid(p["T"])}
        for p in pairs]
json.dump({"format": "speal-dataset/1", "setting": "3dmatch",
           "thresholds": {"rre_deg": 15.0, "rte_m": 0.3}, "pairs": rows},
          open(f"{dst}/manifest.json", "w"), indent=1)
PY
datasets+=(3dmatch)
# The bench pair as a one-pair speal-dataset/1 folder (its gt.npy: a 4 × 4 little-endian f32).
python3 - "$SHARED/data/bench" "$OUT/data/bench" <<'PY'
import json, os, struct, sys
src, dst = sys.argv[1], sys.argv[2]
os.makedirs(dst, exist_ok=True)
raw = open(f"{src}/gt.npy", "rb").read()
header = struct.unpack("<H", raw[8:10])[0]
assert b"'<f4'" in raw[10:10 + header] and b"(4, 4)" in raw[10:10 + header], "gt.npy: not a 4x4 f32"
g = struct.unpack("<16f", raw[10 + header:10 + header + 64])
rel = lambda f: os.path.relpath(os.path.join(src, f), dst)
rows = [{"id": "bench", "ref": rel("ref.npy"), "src": rel("src.npy"),
         "transform": [list(map(float, g[4 * i:4 * i + 4])) for i in range(4)]}]
json.dump({"format": "speal-dataset/1", "setting": "kitti",
           "thresholds": {"rre_deg": 5.0, "rte_m": 2.0}, "pairs": rows},
          open(f"{dst}/manifest.json", "w"), indent=1)
PY
datasets+=(bench)

for d in "${datasets[@]}"; do
    headings=${HEADINGS:-1}
    [ "$d" = forest ] && headings=${FOREST_HEADINGS:-4}
    for i in 0 1; do
        say "$SPEAL" eval --model "${models[$i]}" --dataset "$OUT/data/$d" --headings "$headings" \
            --json "$OUT/${names[$i]}-$d.json" || true
    done
    say "$SPEAL" baseline --dataset "$OUT/data/$d" --json "$OUT/baseline-$d.json" || true
done

python3 - "$OUT" "${datasets[@]}" <<'PY'
import json, os, sys
out, datasets = sys.argv[1], sys.argv[2:]
print("| dataset | method | pairs | RR | mean RRE (°) | mean RTE (m) | IR | time / pair |")
print("|---|---|---|---|---|---|---|---|")
for d in datasets:
    for method, key in [("SPEAL", "SPEAL"), ("GeoTransformer (N_s = 0)", "GeoTransformer"),
                        ("FPFH + RANSAC", "baseline")]:
        path = f"{out}/{key}-{d}.json"
        if not os.path.exists(path):
            print(f"| {d} | {method} | – | no report (see the command's error above) | | | | |")
            continue
        r = json.load(open(path))
        s = r["summary"]
        f = lambda v, fmt: "–" if v is None else fmt.format(v)
        errors = [p["error"] for p in r["pairs"] if p.get("error")]
        note = f" ({len(errors)} refused: {errors[0].removeprefix('engine: ')})" if errors else ""
        print(f"| {d} | {method} | {s['pairs']} | {f(s['rr'], '{:.0%}')}{note} | "
              f"{f(s['rre_deg'], '{:.2f}')} | {f(s['rte_m'], '{:.3f}')} | {f(s['ir'], '{:.3f}')} | "
              f"{f(s['time_s'], '{:.2f} s')} |")
PY
