# The pending GPU work, one step per lent-machine call: `bash experiments/gpu_steps.sh STEP [ARGS]`
# from the repo root, carrying .whl (see gpu_env.sh). STEP auto: issue 6's next Brax-scale runs that the record lacks
# and this card may run (below).
# Since session 51 the GPU protocol staggers episode starts (presets.paper), so that a GPU row's final return
# comes from its last 10% as a CPU row's does; every GPU row before it is stale (`--todo` lists them).
# T=SECONDS caps a step's run; SEEDS=N sets the parity step's seeds (3).
# Each step fits one 600 s call with its setup; a 1M-step pair of 10 seeds x 256 envs took 190-390 s
# on one H100/H200 (halfcheetah O2V 241 s, humanoidstandup O2V 357 s and 388 s), so a humanoidstandup step is one
# pair, and a warm machine (30 s idle) takes the next step without a new start.
# Results land in $OUT (merge them here with `--merge FILE`).
# DRY_DEV=NAME (with OUT set) prints the step's commands for a GPU of that name and runs none of them: what a call
# would do on the card it gets, checked here before it spends device time (tests/test_experiments.py).
if [ -n "$DRY_DEV" ]; then
  DEV=$DRY_DEV; timeout() { shift; echo "$*"; }
else
  source experiments/gpu_env.sh || exit 1
  DEV=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)
  python -m pip list 2>/dev/null | grep -i -E "^(jax|nvidia-cu)" > $OUT/pip-jax.txt
fi
echo "device: $DEV"
STEP=${1:-auto}
# auto names the next step: issue 6's Brax-scale runs, the first that the committed record lacks and this card may
# run (`python -m experiments.brax_scale --next CARD`, brax_scale.WANTED's order: halfcheetah's control at our
# agents' preset on the H100, halfcheetah's card since session 61; humanoid's three agents on the first card to start
# it, 50M steps at 2,048 envs, kept as a cut curve if the limit kills a run; ant's discount ablation on the H200, ant's
# card since session 54). ALGOS and SET given by hand win. Halfcheetah's runs took 426-527 s, one per call. Issue 4's
# left are explicit steps: `tp base` (the base sweep in one process, Brax's rollout split included), `tp split` (that
# split beside O2V's alone, into a side record), `tp unroll` (the update-loop A/B) and `tp fill` (the sweep points a
# card's record lacks; `python -m benchmarks.throughput --sweep options seeds envs --seeds 1 4 16 --seed-envs 256
# --plan-for CARD` lists them). Issue 3's parity record is complete
# since session 58, issue 7's transfer rows since session 59, the H100's throughput base sweep since session 60.
if [ "$STEP" = auto ]; then
  NEXT=$(python -m experiments.brax_scale --next "$DEV") || { echo "auto: brax_scale --next failed"; exit 2; }
  IFS=';' read -r NEXT_ENV NEXT_ALGOS NEXT_SET <<< "$NEXT"
  if [ -z "$NEXT_ENV" ]; then echo "auto: the Brax-scale record has nothing left for $DEV"; exit 0; fi
  set -- bs $NEXT_ENV; ALGOS=${ALGOS:-$NEXT_ALGOS}; SET=${SET:-$NEXT_SET}
  STEP=$1; echo "auto: $* $ALGOS${SET:+ --set $SET}"
fi
# keep_metrics DIR PREFIX ALGO...: each run's metrics.jsonl (losses, entropies, option usage per log point) comes
# back beside the side file; only the runs of this step (PREFIX then one of its agents, and that run's variants),
# since a warm machine's runs dir still holds earlier calls' and a call brings back at most 8 files (session 58 lost
# a side file to that limit; session 59's second step of a call brought back its pair's earlier agents)
keep_metrics() { local dir=$1 prefix=$2 a d; shift 2
  for a in "$@"; do for d in "$dir/$prefix$a/" "$dir/$prefix$a"-*/; do
    [ -f "$d/metrics.jsonl" ] && cp "$d/metrics.jsonl" "$OUT/$(basename "$d").metrics.jsonl"; done; done; return 0; }
# seed_out FILE: $OUT starts from the committed FILE unless $OUT has it already, so that a call which chains two steps
# keeps the first one's results
seed_out() { [ -f "$OUT/$(basename "$1")" ] || cp "$1" "$OUT/"; }
# m1m NAME TASK ALGO...: paper-protocol pairs into $OUT/NAME.json; the runs of TASK alone come back
m1m() { timeout ${T:-540} python -m experiments.mujoco_1m --seeds 10 --out $OUT/$1.json --runs-dir ${RUNS:-/tmp/runs} \
          --tasks $2 --algos "${@:3}"; r=$?
        keep_metrics ${RUNS:-/tmp/runs} $2- "${@:3}"; return $r; }
case "$STEP:$DEV" in
  # our seeds of the current --preset brax (~150 s each on an H100); seeds already in the record are skipped, so
  # SEEDS=4 runs a fourth once the three are there
  parity:*)
    seed_out benchmarks/results/brax_parity.json
    timeout ${T:-545} python -m benchmarks.brax_parity --seeds ${SEEDS:-3} --only ours --out $OUT/brax_parity.json ;;
  # issue 3: Brax's seeds that lack training diagnostics, again (session 57 reran all three, 208-230 s each; the record
  # is an H100's)
  pbrax:*H100*)
    seed_out benchmarks/results/brax_parity.json
    timeout ${T:-545} python -m benchmarks.brax_parity --seeds 3 --only brax --rerun-undiagnosed --out $OUT/brax_parity.json ;;
  pbrax:*) echo "pbrax extends the parity record of an H100; this is $DEV"; exit 2 ;;
  # one (task, agent) of issue 6 per call, staggered. Sessions 52, 54 and 55 (H200) ran humanoidstandup's five
  # (324-370 s) and halfcheetah's five (176-215 s each; PPOC and AHP in one call, 395 s); --merge moved each CPU
  # row it replaced to `halfcheetah/ALGO device=cpu`. $OUT starts empty, so a step reruns its rows from scratch
  hc:*) m1m hc halfcheetah ${2:-ppo} ;;
  hsu:*) m1m hsu humanoidstandup ${2:-ppoc} ;;
  # issue 6's Brax-scale rows (ant: session 54, H200, 487 s for all three). An env's runs are one device's, and
  # the record names each env's (`devices`; since session 60 the envs may differ), so $OUT starts from the committed
  # record on any card: its runs at the same steps are skipped, and an env with another card's runs is refused
  # before anything trains. Copy $OUT's file back. O2V and Brax's PPO first, so that a run cut
  # by the time limit loses our ppo (which the parity benchmark measures against Brax's already), not the comparison.
  # A halfcheetah run is ~520 s (session 56: o2v at ten evals did not finish in 540 s on an H200; session 61 at four
  # evals, H100: o2v 527 s, Brax 514 s), one per call:
  # --budget-s starts no run that its env's longest recorded one says would end past the time limit; since session
  # 62 a run the limit kills keeps its eval points in the record (`cut`), which --budget-s reads as its least length
  # Since session 61 ALGOS=ppo_gpu runs the control (our ppo at O2V's GPU preset) and SET="FIELD=VALUE ..." an
  # ablation of our agents (e.g. ALGOS=o2v SET="discount=0.99"), each under its own key in the record
  # SETS="A;B;...": several ablations one after another in one call (ant's runs are ~150 s, so three fit), each
  # with what is left of T; a later one that cannot finish is not started (--budget-s)
  bs:*)
    seed_out experiments/results/brax_scale.json
    IFS=';' read -ra ABLATIONS <<< "${SETS:-${SET:-}}"
    [ ${#ABLATIONS[@]} -eq 0 ] && ABLATIONS=("")
    T0=$SECONDS
    for ab in "${ABLATIONS[@]}"; do
      LEFT=$(( ${T:-560} - (SECONDS - T0) ))
      [ $LEFT -gt 20 ] || break
      timeout $LEFT python -m experiments.brax_scale --envs ${2:-ant} --algos ${ALGOS:-o2v brax ppo} \
        $(for s in $ab; do printf -- '--set %s ' "$s"; done)--budget-s $(( LEFT - 20 )) --out $OUT/brax_scale.json
    done ;;
  # `python -m experiments.transfer --todo --device gpu` lists the rows left (none since session 59: all six pairs x
  # o2v ppo dac ran staggered in sessions 55-59); 2M-step pairs took 80-280 s (walker o2v 265-272 s, dac 223-226 s,
  # ppo 150-180 s on an H100; cheetah's three 582 s in one call, DAC cut at 1M), so two fit a call:
  # on the still-warm machine `ALGOS=dac bash experiments/gpu_steps.sh tr PAIR` resumes a cut pair from /tmp/truns
  # (reacher dac, session 25: $OUT starts empty, so name only the cut agent); ALGOS picks the agents
  tr:*) timeout ${T:-540} python -m experiments.transfer --pairs ${2:-cheetah} --algos ${ALGOS:-o2v dac} --seeds 10 --out $OUT/t.json --runs-dir ${TRUNS:-/tmp/truns}
        keep_metrics ${TRUNS:-/tmp/truns} ${2:-cheetah}- ${ALGOS:-o2v dac} ;;
  # issue 4, seeded from this card's committed record, whose other rows it keeps, and written row by row, so a cut
  # call keeps what it measured. tp base: raw MJX, Brax's PPO and our ppo / o2v / dac at ant's 4,096 envs in one
  # process, so that every ratio is of one run (H100: session 60, 481 s; since session 63 Brax's row also times its
  # rollout alone, the split of Brax's iteration that says where O2V's last 13 ms are; a base sweep of fewer agents
  # would leave the record's base rows from two processes, so `tp split` measures that split alone). tp fill: the points of the K, seeds (256 envs each) and num_envs sweeps that the record lacks (the
  # H200's lacks 11; the H100's 4 after session 60's six in 470 s and session 61's four in 274 s; `--plan-for CARD`
  # lists them), in that order; a cut call's rerun goes on where it stopped once $OUT's file is copied to
  # benchmarks/results (a later call's $OUT starts from the committed record)
  tp:*)
    F=$(python -c "from benchmarks.results_file import device_path; print(device_path('benchmarks/results', 'throughput', '$DEV'))")
    [ -f "$F" ] && seed_out "$F"
    case "${2:-base}" in
      base) timeout ${T:-560} python -m benchmarks.throughput --sweep base --algos ${ALGOS:-ppo o2v dac} --out-dir $OUT ;;
      # SEED_ENVS sets the seeds sweep's envs per seed (256, the paper protocol's): at 256 the target's 10x cannot be
      # reached, since 16 seeds of 256 are one seed of 4,096's work (H100, session 62: 8.70x against that ceiling's
      # 9.36x); SEED_ENVS=64 asks where one seed is latency-bound enough for vmapped seeds to fill the card
      fill) timeout ${T:-560} python -m benchmarks.throughput --sweep options seeds envs --seeds 1 4 16 \
              --seed-envs ${SEED_ENVS:-256} --no-brax --missing --out-dir $OUT ;;
      # O2V with its update loop unrolled (TrainConfig.update_unroll) beside the rolled loop, in one process and
      # into a side record ($OUT/unroll), so the card's record keeps its base sweep's same-process rows
      # (session 61, H100: N = 2 / 4 / 8 ran 2.2 / 2.6 / 2.7% faster than rolled). Since then Brax's PPO runs in it
      # too, so that the unrolled O2V's ratio to Brax comes from one process (the target's measure), and the rows
      # are a 2 x 2 of flat / tree carry by rolled / N = 2 (session 14: the tree carry alone 1.4%); 473 s in session
      # 62, whose N = 2 ran 2.7% faster than rolled again, so the GPU preset's unroll is 2 since: the o2v rows run
      # it and the o2vunroll rows UNROLL (default 1, the rolled loop)
      unroll) timeout ${T:-560} python -m benchmarks.throughput --algos o2v o2vtree o2vunroll o2vtreeunroll \
                --update-unroll ${UNROLL:-1} --out-dir $OUT/unroll ;;
      # Brax's rollout / update split beside O2V's in one process (raw MJX, Brax's PPO, O2V; ALGOS="ppo o2v" adds our
      # PPO, ~90 s more), into a side record ($OUT/split), so the card's record keeps its base sweep's one-process rows
      split) timeout ${T:-420} python -m benchmarks.throughput --sweep base --algos ${ALGOS:-o2v} --out-dir $OUT/split ;;
      *) echo "tp base|fill|unroll|split, not $2"; exit 2 ;;
    esac ;;
  flags:*)
    SP=$(python -c "import jaxlib,os;print(os.path.dirname(os.path.dirname(jaxlib.__file__)))")
    for f in $(find $SP/jaxlib $SP/jax_plugins $SP/jax_cuda* -name '*.so*' 2>/dev/null); do strings $f | grep -oE 'xla_gpu_[a-z0-9_]*(split|gemm|autotun|command_buffer)[a-z0-9_]*'; done | sort -u > $OUT/xla_flags.txt; wc -l $OUT/xla_flags.txt
    timeout 250 python -m benchmarks.throughput --algos o2v --no-brax --out-dir $OUT/default
    XLA_FLAGS=--xla_gpu_enable_triton_gemm=false timeout 250 python -m benchmarks.throughput --algos o2v --no-brax --out-dir $OUT/notriton ;;
  # issue 3/4: the recompute's next-value bootstraps at Brax's ant size (~2 min; session 50, H200: 1.02x)
  rc:*) timeout ${T:-300} python -m benchmarks.recompute_cost --num-envs 4096 | tail -1 > $OUT/recompute_cost.json ;;
  # issue 4: the line-search cap that keeps the physics (4 / 8; 8 / 8 on humanoidstandup), at GPU scale
  phys:*) timeout ${T:-400} python -m benchmarks.physics_cost --envs halfcheetah hopper walker2d --num-envs 4096 --steps 200 \
            --budget 4 8 --stability-steps 1000 --out-dir $OUT
          timeout 150 python -m benchmarks.physics_cost --envs humanoidstandup --num-envs 4096 --steps 200 --budget 8 8 \
            --stability-steps 1000 --out-dir $OUT ;;
  seeds:*) timeout 560 python -m benchmarks.throughput --sweep seeds --algos o2v --no-brax --seeds 1 16 --seed-envs 64 --out-dir $OUT/seeds64 ;;
  *) echo "unknown step $STEP"; exit 2 ;;
esac
echo "files:"; ls $OUT
