#!/usr/bin/env bash
# The batch-RL results' store (docs/LEARNER.md, "Results"): built with the real actors, storage and
# reward service, state only (--cameras none), then oracle-sketched and annotated by learned reward models.
#
#   learner/experiments/build_store.sh runs/store            # DIR (default runs/store); PORT=7461 NS=results to override
#
# 1. one `flywheel storage` on the store, then per task a group of `flywheel actor` processes run in parallel
#    (actor-i seeded 1000 * i, episode k of an actor seeded 1000 * i + k; train conditions):
#      lift_green          3 expert actors x 50 + 2 random_watcher x 50   = 250 episodes of 200 steps
#      stack_green_on_red  2 expert actors x 50 + 1 random_watcher x 50   = 150
#      lift_cloth          1 expert x 20                                  =  20
#      reach               1 expert x 50 + 1 random_watcher x 50          = 100 of <= 100 steps
#    SCALE (default 1) multiplies every actor's episodes: SCALE=12 gives about 1.05M steps (6,240 episodes;
#    an actor's episode seeds stay below the next actor's while SCALE < 20).
#    TASKS (default all four) picks which groups run, e.g. to resume an interrupted build. The scripted actors
#    err as MISTAKES says (default counterfactual: gripper mistakes, drops and re-grasps, tilted rotations;
#    MISTAKES=paper gives the stores built before it; actors/policies/mistakes.py), recorded per episode.
# 2. a storage service on the store; `flywheel oracle-sketch` sketches the first SKETCHES (120) episodes of
#    lift_green and of stack_green_on_red (2 simulated annotators each); `flywheel reward` trains one state
#    reward model per task from them and annotates every stored episode (all tasks) with each; the script
#    stops it once no complete episode lacks either annotation.
set -euo pipefail
DIR=${1:-runs/store}
PORT=${PORT:-7461}
NS=${NS:-results}
SKETCHES=${SKETCHES:-120}
MISTAKES=${MISTAKES:-counterfactual}
SCALE=${SCALE:-1}
[ "$SCALE" -ge 1 ] && [ "$SCALE" -lt 20 ] || { echo "SCALE must be 1..19 (actor seeds are 1000 apart)"; exit 2; }
FW=${FW:-.venv/bin/flywheel}
export MUJOCO_GL=${MUJOCO_GL:-egl}
BUS=(--namespace "$NS" --connect "tcp/127.0.0.1:$PORT")
TASKS=${TASKS:-lift_green stack_green_on_red lift_cloth reach}
mkdir -p "$DIR/logs"

nice -n 10 "$FW" --log-level WARNING storage --data-dir "$DIR" --listen "tcp/127.0.0.1:$PORT" --namespace "$NS" \
  >>"$DIR/logs/storage.log" 2>&1 &
STORAGE=$!
trap '[ -n "${STORAGE:-}" ] && kill $STORAGE 2>/dev/null; [ -n "${REWARD:-}" ] && kill $REWARD 2>/dev/null; true' EXIT

actors() {  # task, episodes per actor, then one policy per actor
  local task=$1 episodes=$2 i=0 pids=()
  shift 2
  for policy in "$@"; do
    nice -n 10 "$FW" --log-level WARNING actor --actor-id "actor-$i" --policy "$policy" --task "$task" \
      --episodes "$episodes" --seed $((1000 * i)) --cameras none --spool-dir "$DIR/spool" --mistakes "$MISTAKES" \
      "${BUS[@]}" \
      >>"$DIR/logs/actor-$task-$i.log" 2>&1 &
    pids+=($!)
    i=$((i + 1))
  done
  for pid in "${pids[@]}"; do wait "$pid"; done  # each actor exits 0 once storage acknowledged all its episodes
}
for task in $TASKS; do
  case $task in
    lift_green) actors lift_green $((50 * SCALE)) expert expert expert random_watcher random_watcher ;;
    stack_green_on_red) actors stack_green_on_red $((50 * SCALE)) expert expert random_watcher ;;
    lift_cloth) actors lift_cloth $((20 * SCALE)) expert ;;
    reach) actors reach $((50 * SCALE)) expert random_watcher ;;
    *) echo "unknown task $task"; exit 2 ;;
  esac
done

for task in lift_green stack_green_on_red; do
  for try in $(seq 10); do  # retried until storage answers on the bus
    "$FW" oracle-sketch --task "$task" --annotators 2 --limit "$SKETCHES" "${BUS[@]}" && break
    sleep 2
  done
done
nice -n 10 "$FW" --log-level INFO reward --tasks lift_green,stack_green_on_red --variant state \
  --model-dir "$DIR/reward_models" --min-sketches 20 --annotate-batch 64 --poll-interval-s 1 "${BUS[@]}" \
  >>"$DIR/logs/reward.log" 2>&1 &
REWARD=$!
missing() {
  "$FW" query --data-dir "$DIR" --format csv "SELECT count(*) FROM episodes e WHERE e.complete AND e.file_path <> '' AND
    (SELECT count(DISTINCT a.task) FROM reward_annotations a WHERE a.episode_id = e.episode_id
     AND a.task IN ('lift_green', 'stack_green_on_red')) < 2" | tail -n 1
}
until [ "$("$FW" query --data-dir "$DIR" --format csv "SELECT count(*) FROM reward_models" | tail -n 1)" -ge 2 ] \
      && [ "$(missing)" -eq 0 ]; do
  kill -0 $REWARD || { echo "reward service died; see $DIR/logs/reward.log"; exit 1; }
  sleep 5
done
kill $REWARD; wait $REWARD || true; REWARD=
kill $STORAGE; wait $STORAGE || true; STORAGE=

"$FW" query --data-dir "$DIR" "SELECT task, episode_type, count(*) AS episodes, sum(num_steps) AS steps,
  round(avg(env_success), 2) AS success FROM episodes GROUP BY 1, 2 ORDER BY 1, 2"
"$FW" query --data-dir "$DIR" "SELECT task, version, num_sketches FROM reward_models ORDER BY 1, 2"
du -sh "$DIR"/episodes "$DIR"/nes.sqlite3
