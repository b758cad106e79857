"""Replay one held-out episode of a long-study policy; log its actions against the scripted expert's
at each visited state (the expert's action is what the demos would have done there).
    python experiments/stage2_lowdata/replay.py RUN K TASK IDX   (RUN: a run directory, e.g. LONG/vidman/seed1)"""
import json, sys
import numpy as np
from vidman.models import load_policy
from vidman.sim.rollout import cached_env, _seed_everything
run, k, task, idx = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
ev = json.load(open(f"{run}/eval/eval.json"))
ep = [e for e in ev["episodes"] if e["task"] == task and e["config_index"] == idx][0]
pol = load_policy(f"{run}/model", "cpu", k)
env = cached_env(task, ("corner", "gripperPOV"), 64, 300, raw_obs=False)
_seed_everything(ep["seed"]); pol.reset()
obs = env.reset((ep["config_seed"], idx))
rows = []
done = False
while not done:
    exp = env.expert_action()
    a = np.asarray(pol.select_action(obs), np.float32)
    rows.append((obs["state"].copy(), a, np.clip(exp, -1, 1)))
    obs, _, succ, done = env.step(a)
print(run, k, task, idx, "success", succ, "len", env.steps, "(recorded:", ep["success"], ep["length"], ")")
for t in range(0, len(rows), 10):
    s, a, e = rows[t]
    print(f"t={t:3d} hand={np.round(s[:3],3)} grip={s[3]:.2f} act={np.round(a,2)} expert={np.round(e,2)}")
