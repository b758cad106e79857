#!/usr/bin/env bash
# Issue #29's data-efficiency study on the 4 tasks the pilot chose (pilot.sh writes PILOT/choice.json).
#   bash experiments/data_efficiency/run.sh PILOT OUT [SEEDS]
# N = 3 and 10 labelled demos a task, M = 0 and 100 action-free videos a task (seed-2 configurations,
# neither the demos' nor the evaluation's), 5 videos of every other MT50 task; arms VidMan, co-train,
# VidMan-GPT (M = 100), stage 2 from scratch, image BC; the quickstart's budget (1000 + 1200 steps at batch
# 32, tiny preset), 8 shifted views for every arm, 30 held-out episodes a task and seed, 300-step limit.
# SEEDS (default 3). Resumable, and re-running with more seeds adds them: `vidman data-efficiency` skips
# what is done. Python and source: experiments/env.sh.
# PILOT: the pilot's directory (its choice.json) or the committed record docs/results/data_efficiency/pilot.json.
# ADOPT=RESULTS_JSON: an earlier study's results.json (e.g. the committed docs/results/data_efficiency/results.json)
# whose scored runs count as done, so a study whose OUT was lost goes on from its record (vidman data-efficiency --adopt).
# DEMOS=3 (or 10): only those N's cells, to run the study as two processes on two cores, each in its own OUT;
# to join them, move the DEMOS=3 OUT's runs/ and stage1/ into the DEMOS=10 OUT (the one of the largest N, whose
# profile.json a joined study keeps) and run this again there with DEMOS=3,10 ADOPT=THE_DEMOS_3_OUT/results.json.
set -euo pipefail
source "$(dirname "$0")/../env.sh"
PILOT=$1 OUT=$2 SEEDS=${3:-3}
CHOICE=$PILOT; [ -d "$PILOT" ] && CHOICE=$PILOT/choice.json
TASKS=$("$PY" -c "import json, sys; d = json.load(open(sys.argv[1])); print(','.join(d.get('choice', d)['chosen']))" "$CHOICE")
$V data-efficiency ${ADOPT:+--adopt "$ADOPT"} --out "$OUT" --tasks "$TASKS" --demos "${DEMOS:-3,10}" --videos 0,100 --seeds "$SEEDS" \
  --stage1-steps 1000 --stage2-steps 1200 --eval-episodes 30 --shift-views 8 --shift-pad 4 --workers 1
