#!/usr/bin/env bash
# three lanes of one torch thread each; waits for the first runs (A seeds 0, 1 and the 5000-step stage 1)
set -u
R="bash /work/main/scripts/stage2_s1views/run.sh /work/wt-s1v /work/exp/q /work/exp/s1v"
export OMP_NUM_THREADS=1
waitfor() { while pgrep -f "$1" >/dev/null; do sleep 20; done; }
waitpid() { while kill -0 "$1" 2>/dev/null; do sleep 20; done; }
A="env S1STEPS=1000" B="env S1STEPS=5000"
lane1() { waitpid 29322; $B $R stage1 > stage1-5000b.log 2>&1
  $B $R stage2 0 > s2-v8-5000-0.log 2>&1; $B $R stage2 2 > s2-v8-5000-2.log 2>&1
  for s in 1200 2000; do $B $R eval 2 $s > ck-5000-2-$s.log 2>&1; done; }
lane2() { waitpid 29320; $A $R stage2 2 > s2-v8-2.log 2>&1
  for s in 1200 2000; do $A $R eval 0 $s > ck-1000-0-$s.log 2>&1; done
  waitfor "s1v8-5000/seed0 --steps"; for s in 1200 2000; do $B $R eval 0 $s > ck-5000-0-$s.log 2>&1; done
  for s in 1200 2000; do $A $R eval 2 $s > ck-1000-2-$s.log 2>&1; done; }
lane3() { waitpid 29321; waitpid 29322; $B $R stage2 1 > s2-v8-5000-1.log 2>&1
  for s in 1200 2000; do $A $R eval 1 $s > ck-1000-1-$s.log 2>&1; done
  for s in 1200 2000; do $B $R eval 1 $s > ck-5000-1-$s.log 2>&1; done; }
lane1 & lane2 & lane3 & wait
echo done > lanes.done
