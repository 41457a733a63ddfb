#!/usr/bin/env bash
# The paper's loop on the batch-RL store (docs/LEARNER.md, "The loop"): train offline, deploy, store, sketch, retrain.
#
#   learner/experiments/iterate.sh /tmp/fw/store runs/loop 3        # STORE (learner/experiments/build_store.sh), OUT, ITERATIONS
#
# Iteration k (1..ITERATIONS) runs, one phase after the other:
# 1. train: `python -m learner.experiments.d4pg train` on the store as it is now, from scratch, into OUT/iter-k,
#    STEPS updates (default 6000) evaluated every EVAL_EVERY (default 1000).
#    Training reads the store only (no cage interaction); its evaluation runs the normal / hard / unseen sets.
# 2. deploy: one `flywheel storage` on the store; `flywheel learner --linger` resumed from a copy of that
#    run's checkpoint serves its weights as policy `loop-k` without training further; once NES records them,
#    ACTORS `flywheel actor --policy DEPLOY:loop-k --exploration-noise NOISE` processes each store
#    EPISODES / ACTORS episodes of TASK on the train conditions (seeds 100000 * k + 1000 * i + episode), state only.
#    DEPLOY is `intervene` (default: the simulated intervener, the task's scripted expert taking over when the
#    agent stalls or loses progress and handing back; such episodes are typed 'intervention') or `agent`.
# 3. sketch and annotate: `flywheel oracle-sketch` sketches SKETCH of this iteration's episodes (2 simulated
#    annotators each), `flywheel reward` retrains TASK's reward model once RETRAIN new sketches are in and
#    annotates every stored episode with the newest model; the phase ends when no episode lacks it.
# Each generation appends one JSON line to OUT/generations.jsonl (store size, updates, evaluation, what it collected,
# the reward model after it, wall times).
# The store then holds the agent's episodes (episode_type 'agent' or 'intervention', policy version = the run's updates),
# and iteration k + 1 trains on all of it. TRAIN_FLAGS are passed to every training run, ACTOR_FLAGS to every
# deploying actor (e.g. --intervention-rules '{"hold_steps": [20, 60]}' for longer takeovers), and TASK_FILTER (an SQL
# condition, e.g. "task = 'lift_green' AND complete AND episode_type <> 'random_watcher'") as its --task-filter.
# To clone only what the newest reward model rates a success, add e.g. "AND EXISTS (SELECT 1 FROM reward_latest r
# WHERE r.episode_id = episodes.episode_id AND r.task = 'lift_green' AND r.max_value >= 0.9)" (docs/LEARNER.md).
set -euo pipefail
STORE=${1:?usage: learner/experiments/iterate.sh STORE OUT [ITERATIONS]}
OUT=${2:?usage: learner/experiments/iterate.sh STORE OUT [ITERATIONS]}
ITERATIONS=${3:-3}
FIRST=${FIRST:-1}
TASK=${TASK:-lift_green}
EPISODES=${EPISODES:-100}
ACTORS=${ACTORS:-4}
NOISE=${NOISE:-0.3}
DEPLOY=${DEPLOY:-intervene}
SKETCH=${SKETCH:-30}
RETRAIN=${RETRAIN:-50}
STEPS=${STEPS:-6000}
EVAL_EVERY=${EVAL_EVERY:-1000}
TASK_FILTER=${TASK_FILTER:-}
ACTOR_FLAGS=${ACTOR_FLAGS:-}
eval "ACTOR_ARGS=($ACTOR_FLAGS)"  # word-split as a shell would: a JSON argument keeps its quotes' grouping
TRAIN_FLAGS=${TRAIN_FLAGS---torso-dim 128 --core-dim 128 --actor-lr 3e-4 --critic-lr 3e-4 --normalise-inputs}
PORT=${PORT:-7462}
NS=${NS:-loop}
FW=${FW:-.venv/bin/flywheel}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
BUS=(--namespace "$NS" --connect "tcp/127.0.0.1:$PORT")
mkdir -p "$OUT" "$STORE/logs"
PIDS=()     # storage, learner, reward service of the running iteration
ACTOR_PIDS=()
cleanup() { for pid in "${PIDS[@]}" "${ACTOR_PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done; }
trap cleanup EXIT
trap 'exit 143' TERM  # so that the EXIT trap stops the services
trap 'exit 130' INT
alive() { for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null || { echo "a service died; see $STORE/logs/loop-*.log"; exit 1; }; done; }
query() { "$FW" query --data-dir "$STORE" --format csv "$1" | tail -n 1; }
unannotated() {  # complete episodes without an annotation by TASK's newest reward model
  query "SELECT count(*) FROM episodes e WHERE e.complete AND e.file_path <> '' AND NOT EXISTS (
    SELECT 1 FROM reward_annotations a WHERE a.episode_id = e.episode_id AND a.task = '$TASK'
    AND a.version = (SELECT max(version) FROM reward_models WHERE task = '$TASK'))"
}

for k in $(seq "$FIRST" "$ITERATIONS"); do
  run="$OUT/iter-$k"
  began=$SECONDS
  store_before=$(query "SELECT count(*) || '|' || sum(num_steps) FROM episodes WHERE complete")
  echo "== iteration $k: train on $(query "SELECT count(*) || ' episodes, ' || sum(num_steps) || ' steps' FROM episodes WHERE complete")"
  # shellcheck disable=SC2086
  nice -n 10 "$PY" -m learner.experiments.d4pg train --data-dir "$STORE" --task "$TASK" --ablation full --steps "$STEPS" \
    --eval-every "$EVAL_EVERY" --seed 0 $TRAIN_FLAGS ${TASK_FILTER:+--task-filter "$TASK_FILTER"} --out "$run" >"$run.log" 2>&1
  tail -n 3 "$run.log"
  trained=$SECONDS

  rm -rf "$run/serve"; cp -r "$run/checkpoint" "$run/serve"
  nice -n 10 "$FW" --log-level WARNING storage --data-dir "$STORE" --listen "tcp/127.0.0.1:$PORT" --namespace "$NS" \
    >>"$STORE/logs/loop-storage.log" 2>&1 &
  PIDS=($!)
  nice -n 10 "$FW" --log-level WARNING learner --checkpoint-dir "$run/serve" --updates "$STEPS" --linger \
    --policy-name "loop-$k" --task "$TASK" --reward-source "annotation:$TASK:latest" "${BUS[@]}" \
    >>"$STORE/logs/loop-learner-$k.log" 2>&1 &
  PIDS+=($!)
  nice -n 10 "$FW" --log-level INFO reward --tasks "$TASK" --variant state --model-dir "$STORE/reward_models" \
    --min-sketches 20 --retrain-every "$RETRAIN" --annotate-batch 64 --poll-interval-s 1 "${BUS[@]}" \
    >>"$STORE/logs/loop-reward.log" 2>&1 &
  PIDS+=($!)
  until [ "$(query "SELECT count(*) FROM policies WHERE name = 'loop-$k'")" -gt 0 ]; do  # its weights are out
    alive; sleep 1
  done
  ACTOR_PIDS=()
  for i in $(seq 0 $((ACTORS - 1))); do
    nice -n 10 "$FW" --log-level WARNING actor --actor-id "loop-$k-$i" --policy "$DEPLOY:loop-$k" --task "$TASK" \
      --exploration-noise "$NOISE" --episodes $((EPISODES / ACTORS)) --seed $((100000 * k + 1000 * i)) \
      --cameras none --spool-dir "$STORE/spool" "${BUS[@]}" ${ACTOR_FLAGS:+"${ACTOR_ARGS[@]}"} \
      >>"$STORE/logs/loop-actor-$k-$i.log" 2>&1 &
    ACTOR_PIDS+=($!)
  done
  for pid in "${ACTOR_PIDS[@]}"; do
    wait "$pid" || { echo "actor $pid failed; see $STORE/logs/loop-actor-$k-*.log"; exit 1; }
  done
  ACTOR_PIDS=()
  if [ "$SKETCH" -gt 0 ]; then  # this iteration's episodes only (agent or intervention: the policy name says)
    "$FW" oracle-sketch --task "$TASK" --annotators 2 --limit "$SKETCH" --policy-name "loop-$k" "${BUS[@]}"
  fi
  sketches=$(query "SELECT count(*) FROM reward_sketches WHERE task = '$TASK'")
  # the reward model retrains once RETRAIN new sketches are in; then every episode gets its annotation
  until [ "$(query "SELECT coalesce(max(num_sketches), 0) FROM reward_models WHERE task = '$TASK'")" -gt \
          $((sketches - RETRAIN)) ] && [ "$(unannotated)" -eq 0 ]; do
    alive; sleep 5
  done
  cleanup; wait || true; PIDS=()
  deployed=$(query "SELECT count(*) || '|' || sum(episode_type = 'intervention') || '|' || round(avg(env_success), 3) ||
    '|' || sum(num_steps) FROM episodes WHERE episode_type IN ('agent', 'intervention') AND policy_name LIKE '%loop-$k'")
  echo "iteration $k agent episodes, with interventions, env success, steps: $deployed"
  model=$(query "SELECT max(version) || '|' || max(num_sketches) FROM reward_models WHERE task = '$TASK'")
  # one JSON line per generation: what it trained on, what it collected, its evaluation, its wall time
  "$PY" - "$run/metrics.json" "$k" "$store_before" "$deployed" "$model" $((trained - began)) $((SECONDS - began)) \
    "$DEPLOY" >>"$OUT/generations.jsonl" <<'PYEOF'
import json, sys
m = json.load(open(sys.argv[1]))
k, store, deployed, model = sys.argv[2], sys.argv[3].split("|"), sys.argv[4].split("|"), sys.argv[5].split("|")
print(json.dumps({"generation": int(k), "deploy": sys.argv[8], "trained_on": {"episodes": int(store[0]), "steps": int(store[1])},
    "updates": m["settings"]["steps"], "final": {s: m["final"][s]["success"] for s in m["final"]},
    "curve_normal": [[p["step"], p["normal"]] for p in m["curve"]], "q_data_final": m["curve"][-1].get("q_mean"),
    "q_policy_final": m["curve"][-1].get("q_policy_mean"),
    "collected": {"episodes": int(deployed[0]), "with_interventions": int(deployed[1] or 0),
                  "env_success": float(deployed[2] or 0), "steps": int(deployed[3] or 0)},
    "reward_model_after": {"version": int(model[0]), "sketches": int(model[1])},
    "wall_s": {"train": int(sys.argv[6]), "generation": int(sys.argv[7])}, "train_timings_s": m["timings_s"]}))
PYEOF
done
for k in $(seq "$FIRST" "$ITERATIONS"); do  # one line per iteration: its training run's final success and mean Q
  "$PY" -c "import json, sys; m = json.load(open(sys.argv[1])); f = m['final']
print('iteration $k:', ', '.join(f'{s} {f[s][\"success\"]:.0%}' for s in f), '| mean Q of data', round(m['curve'][-1]['q_mean'], 1))" \
    "$OUT/iter-$k/metrics.json"
done
