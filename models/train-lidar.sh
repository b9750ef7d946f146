#!/usr/bin/env bash
# Trains, or resumes, the LiDAR models on the synthetic KITTI-like and cross-source training
# sets: `speal-lidar` (run `speal`) and its GeoTransformer ablation
# `geotransformer-lidar` (run `geo`), same data, options and seed; gravity-aligned rotation
# augmentation (headings within ±$HEADING°, tilts within 5°), at most 8 000 points per cloud (the training
# step's budget is measured there). Both runs restarted from step 0 when the layout became
# the present one (backbone init 8, patches of 32: a step under 2 s).
#
# The run `speal-warm` is the SPEAL model warm-started from the ablation at step 9 555 (the
# pack of commit 8fa95d1): backbone, transformer and matching copied, the SEM and `proj_s` fresh,
# the skeleton embedding at zero (`speal train --init-from`), the layout and neighbour limits of
# run `speal`, a fresh Adam; the ablation trains on from the same step beside it, so that both
# have had the same steps at every point of the comparison.
#
#   models/train-lidar.sh data                 generate the data into $DATA (deterministic)
#   models/train-lidar.sh speal|geo|speal-warm [--resume]
#                                              train in $RUNS/<run> (one thread each: run two)
#   models/train-lidar.sh pack speal|geo       a compact copy of the run (f16 weights, bf16 Adam
#                                              moments, log) into models/runs/, to commit
#   models/train-lidar.sh unpack speal|geo     the reverse, before a --resume on a new machine
#
# Stop a run with SIGINT (kill -INT): it writes its checkpoint and exits with code 130.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
DATA=${DATA:-$ROOT/target/lidar/data}
RUNS=${RUNS:-$ROOT/target/lidar/runs}
SPEAL=${SPEAL:-$ROOT/target/release/speal}

# glibc keeps freed memory for reuse (about a third of a step otherwise goes to page faults).
export GLIBC_TUNABLES=glibc.malloc.mmap_threshold=4294967295:glibc.malloc.trim_threshold=68719476736:glibc.malloc.top_pad=1073741824
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
# Adam's initial learning rate: 1e-4 (the official value) until step 751 (SPEAL) and 851
# (ablation) of the present runs, 5e-4 since: the CPU budget is ~10 000 steps, not the
# official ~200 000 (the log's "resumed" lines record each change); back to 1e-4 from steps
# 5 838 (speal-warm) and 16 095 (ablation), once both runs' losses had been flat at 5e-4 for
# ~2 000 steps.
LR=${LR:-1e-4}
# Largest relative heading of the rotation augmentation, degrees: any heading (180) until
# steps 2 342 (SPEAL) and 2 624 (ablation) of the present runs, 45 since (the log's "resumed"
# lines record it). The superpoint features did not learn invariance to any heading within the
# CPU budget, while without the heading draw they separate within a few hundred steps.
HEADING=${HEADING:-45}
# Validation registers with LGR's acceptance radius of the run's config.json: 0.6 m (KITTI's)
# until steps 4 143 (SPEAL) and 5 230 (ablation) of the present runs, 2.0 m since (edited in
# both config.json files; models/calibrate.sh measured it on held-out pairs, and the presets
# carry it now). The radius does not enter the losses: it changes what validation measures
# and which checkpoint is kept as best.

preset() {
    case $1 in
    speal) echo speal-lidar ;;
    geo) echo geotransformer-lidar ;;
    speal-warm) echo speal-lidar ;;
    *) echo "unknown run $1 (speal, geo or speal-warm)" >&2; exit 2 ;;
    esac
}

case ${1:-} in
data)
    for split in train val; do
        pairs=300; [ $split = val ] && pairs=12
        for setting in kitti kitti-cs; do
            "$SPEAL" synth --setting $setting --split $split --pairs $pairs --seed 0 -o "$DATA/$split/$setting"
        done
        # One manifest over both settings, alternating pairs of the two.
        python3 - "$DATA/$split" <<'PY'
import json, sys
root = sys.argv[1]
lists = []
for setting in ["kitti", "kitti-cs"]:
    m = json.load(open(f"{root}/{setting}/manifest.json"))
    rows = []
    for p in m["pairs"]:
        q = dict(p)
        q.update(id=f"{setting}-{p['id']}", ref=f"{setting}/{p['ref']}", src=f"{setting}/{p['src']}", setting=setting)
        rows.append(q)
    lists.append(rows)
pairs = [x for ab in zip(*lists) for x in ab]
json.dump({"format": "speal-dataset/1", "setting": "kitti",
           "thresholds": {"rre_deg": 5.0, "rte_m": 2.0}, "pairs": pairs},
          open(f"{root}/manifest.json", "w"), indent=1)
PY
    done
    ;;
speal | geo | speal-warm)
    run=$1; shift
    model=(--preset "$(preset $run)")
    if [ $run = speal-warm ] && [ "${1:-}" != --resume ]; then
        # Named relative to the working directory: the run's log and train.json record it.
        init=$(realpath --relative-to=. "$RUNS")/geo-9555.safetensors
        [ -f "$init" ] || { mkdir -p "$RUNS"; git -C "$ROOT" show 8fa95d1:models/runs/geo/checkpoint/weights.safetensors > "$init"; }
        model=(--config "$ROOT/models/runs/speal/config.json" --no-calibrate --init-from "$init")
    fi
    exec "$SPEAL" train "${model[@]}" --dataset "$DATA/train" --val "$DATA/val" \
        --out "$RUNS/$run" --steps 100000 --point-limit 8000 --lr "$LR" --decay-epochs 4 \
        --rotation gravity --max-tilt-deg 5 --max-heading-deg "$HEADING" \
        --checkpoint-minutes 10 --val-every 500 --val-limit 24 --quiet "$@"
    ;;
pack)
    run=$2; preset "$run" >/dev/null
    rm -rf "$ROOT/models/runs/$run"
    "$SPEAL" train --out "$RUNS/$run" --pack "$ROOT/models/runs/$run"
    ;;
unpack)
    run=$2; preset "$run" >/dev/null
    mkdir -p "$RUNS/$run"
    cp -r "$ROOT/models/runs/$run"/. "$RUNS/$run/"
    ;;
*)
    sed -n '2,15p' "$0"; exit 2 ;;
esac
