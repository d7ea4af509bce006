#!/usr/bin/env bash
# Ant at Brax scale (GPU preset, 4096 envs): which change closes the gap to Brax PPO?
# Usage on a GPU: bash experiments/ant_ablation.sh OUT_DIR STEPS VARIANT...
# Variants (relative to the GPU preset): clip (first preset: grad clip 0.5, 64x64 tanh critic) |
# noclip (64x64 tanh critic) | bigcritic (the preset itself) | k1 (one option); each writes OUT_DIR/VARIANT/{metrics.jsonl,summary.json}.
set -u
out=$1; steps=$2; shift 2
declare -A flags=(
  [clip]="--max-grad-norm 0.5 --critic-hidden 64,64 --critic-activation tanh"
  [noclip]="--critic-hidden 64,64 --critic-activation tanh"
  [bigcritic]=""
  [k1]="--num-options 1"
)
for v in "$@"; do
  python3 -m o2v_jax.train --env ant --total-steps "$steps" --iterations-per-chunk 6 --no-progress \
    --out "$out/$v" ${flags[$v]} 2>&1 | grep -v "^  step" | tail -n 8
  python3 - "$out/$v" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl")]
pick = lambda s: min(rows, key=lambda r: abs(r["step"] - s))
for s in (10e6, 20e6, 30e6, 45e6, 60e6):
    r = pick(s)
    print(f"  {r['step']:>11,} return {r['episode_return']:.1f} vloss {r.get('action_value_loss', 0):.1f} "
          f"gnorm {r.get('grad_norm', 0):.1f} opt_ent {r.get('option_entropy', 0):.2f} dur {r.get('option_duration', 0):.1f} "
          f"std {r.get('action_std', 0):.2f}")
PY
done
