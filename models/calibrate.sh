#!/usr/bin/env bash
# Calibrates a LiDAR run's registration stage and exports the calibrated blob: LGR's
# acceptance radius (the distance under which a dense correspondence counts as an inlier of a
# hypothesis, and enters the weighted refinement), chosen on a calibration split that neither
# training, validation nor the test split of the table shares: 40 `kitti` and 40 `kitti-cs`
# pairs of the validation split drawn with seed 1 (training validates on seed 0).
#
#   models/calibrate.sh RUN_DIR OUT.speal    (e.g. models/runs/speal models/default/speal-lidar.speal)
#
# For the run's best validation checkpoint and its latest (`checkpoint/weights.safetensors`),
# and each radius of $RADII, exports the f16 blob with `--set registration.acceptance_radius=R`
# and registers the calibration pairs with `speal eval`; keeps the one with the most pairs
# registered over both settings (ties: the best checkpoint, then the smaller radius), copies its
# blob to OUT.speal and prints the grid (RR kitti / RR kitti-cs / IR per cell), the choice and
# the export command that rebuilds it. Reports go to $OUT (default target/calibrate/<run>).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
SPEAL=${SPEAL:-$ROOT/target/release/speal}
RADII=${RADII:-0.6 1.0 1.5 2.0 3.0 4.0 6.0}
[ $# -eq 2 ] || { sed -n '2,16p' "$0"; exit 2; }
run=$(cd "$1" && pwd)
dest=$2
OUT=${OUT:-$ROOT/target/calibrate/$(basename "$run")}
DATA=${DATA:-$ROOT/target/calibrate/data}
mkdir -p "$OUT"

for setting in kitti kitti-cs; do
    # Generated aside and moved in whole, so that runs of this script side by side never read a
    # half-written split.
    if [ ! -f "$DATA/$setting/manifest.json" ]; then
        tmp=$DATA/.$setting.$$
        mkdir -p "$DATA"
        "$SPEAL" synth --setting $setting --split val --pairs 40 --seed 1 -o "$tmp" >&2
        mv -T "$tmp" "$DATA/$setting" 2>/dev/null || rm -rf "$tmp"
    fi
done

checkpoints=(best "$run/best.safetensors")
[ -f "$run/checkpoint/weights.safetensors" ] && checkpoints+=(latest "$run/checkpoint/weights.safetensors")
for ((i = 0; i < ${#checkpoints[@]}; i += 2)); do
    name=${checkpoints[$i]} ckpt=${checkpoints[$((i + 1))]}
    for r in $RADII; do
        blob=$OUT/$name-$r.speal
        "$SPEAL" export --from "$ckpt" --config "$run/config.json" --dtype f16 \
            --set registration.acceptance_radius="$r" -o "$blob" >/dev/null
        for setting in kitti kitti-cs; do
            "$SPEAL" eval --model "$blob" --dataset "$DATA/$setting" \
                --json "$OUT/$name-$r-$setting.json" >/dev/null
        done
        echo "calibrated $name r=$r" >&2
    done
done

choice=$(python3 - "$OUT" "$run" "$RADII" "${checkpoints[@]}" <<'PY'
import json, sys
out, run, radii, pairs = sys.argv[1], sys.argv[2], sys.argv[3].split(), sys.argv[4:]
names = pairs[0::2]
try:
    state = json.load(open(f"{run}/checkpoint/state.json"))
    steps = {"best": (state.get("best") or {}).get("step", ""), "latest": state["step"]}
except (OSError, KeyError, ValueError):
    steps = {}
print("| checkpoint | step | " + " | ".join(f"r = {r} m" for r in radii) + " |", file=sys.stderr)
print("|---|---|" + "---|" * len(radii), file=sys.stderr)
best = None
for rank, name in enumerate(names):
    cells = []
    for j, r in enumerate(radii):
        s = [json.load(open(f"{out}/{name}-{r}-{d}.json"))["summary"] for d in ("kitti", "kitti-cs")]
        hits = sum(round(x["rr"] * x["pairs"]) for x in s)
        cells.append(f"{s[0]['rr']:.0%} / {s[1]['rr']:.0%} / {s[0]['ir']:.3f}")
        key = (hits, -rank, -j)
        if best is None or key > best[0]:
            best = (key, name, r)
    print(f"| {name} | {steps.get(name, '')} | " + " | ".join(cells) + " |", file=sys.stderr)
print(best[1], best[2])
PY
)
read -r name radius <<<"$choice"
cp "$OUT/$name-$radius.speal" "$dest"
ckpt=$1/best.safetensors
[ "$name" = latest ] && ckpt=$1/checkpoint/weights.safetensors
echo "chosen: $name checkpoint, acceptance radius $radius m -> $dest" >&2
echo "speal export --from $ckpt --config $1/config.json --dtype f16 --set registration.acceptance_radius=$radius -o $dest"
