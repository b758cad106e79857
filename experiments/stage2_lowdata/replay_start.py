"""The first 30 steps of each held-out drawer-open/door-open configuration: the policy's x/y action
against the scripted expert's at the same state, per config (does the policy read where the target is?).
    python experiments/stage2_lowdata/replay_start.py RUN K TASK   (RUN: a run directory, e.g. LONG/vidman/seed1)"""
import json, sys
import numpy as np
from vidman.models import load_policy
from vidman.sim.rollout import cached_env, _seed_everything
run, k, task = sys.argv[1], int(sys.argv[2]), sys.argv[3]
ev = json.load(open(f"{run}/eval/eval.json"))
pol = load_policy(f"{run}/model", "cpu", k)
env = cached_env(task, ("corner", "gripperPOV"), 64, 300, raw_obs=False)
P, E = [], []
for ep in [e for e in ev["episodes"] if e["task"] == task]:
    _seed_everything(ep["seed"]); pol.reset()
    obs = env.reset((ep["config_seed"], ep["config_index"]))
    pa, ea = [], []
    for t in range(30):
        ea.append(np.clip(env.expert_action(), -1, 1)); a = pol.select_action(obs); pa.append(a)
        obs, _, succ, done = env.step(a)
    pa, ea = np.array(pa), np.array(ea)
    P.append(pa[:, :3].mean(0)); E.append(ea[:, :3].mean(0))
    print(f"cfg {ep['config_index']} success={ep['success']!s:5} policy xyz(mean t<30)={np.round(pa[:, :3].mean(0), 2)} expert={np.round(ea[:, :3].mean(0), 2)}")
P, E = np.array(P), np.array(E)
print(run, k, task, "corr(policy, expert) over configs per axis:", [round(float(np.corrcoef(P[:, i], E[:, i])[0, 1]), 2) for i in range(3)],
      "mean abs err:", np.round(np.abs(P - E).mean(0), 3))
