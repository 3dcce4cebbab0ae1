#!/usr/bin/env bash
# val5.sh NAME CHECKPOINT SET...: the agent alone on validation sets (v500, v501, v503, v504,
# hard502: 15 episodes each at T = 100, never the test seeds), in runs/val5/SET/NAME; prints P,
# asks, ITB and the worst episode's final P for each set. A finished set is not run again.
set -u
cd "$(dirname "$0")/../../.."
name=$1; ckpt=$2; shift 2
for set_ in "$@"; do
  case $set_ in
    v500) args="--seed 500";;
    v501) args="--seed 501";;
    v503) args="--seed 503";;
    v504) args="--seed 504";;
    hard502) args="--seed 502 --n-obs 15-20 --decoys 2";;
    *) echo "unknown set $set_"; exit 2;;
  esac
  out=runs/val5/$set_/$name
  mkdir -p runs/val5/$set_
  [ -f $out/results.json ] || nice -n ${NICE:-10} .venv/bin/curiosity evaluate --workers 1 --strategies agent --checkpoint $ckpt --episodes 15 --budget 100 $args --out $out > $out.log 2>&1
  .venv/bin/python - $out/results.json $set_ $name <<'PY'
import json, sys
a = json.load(open(sys.argv[1]))["strategies"]["agent"]
worst = min(e["P"][-1] for e in a["episodes"])
print(f"{sys.argv[2]} {sys.argv[3]}: P {a['P_T']:.3f} u {a['sum_u']:.2f} ITB {a['itb']:.3f} worst {worst:.3f}")
PY
done
