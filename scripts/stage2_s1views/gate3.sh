#!/usr/bin/env bash
K=$1
while true; do
  a=$(pgrep -fc "python -m vidman.cli"); sleep 60; b=$(pgrep -fc "python -m vidman.cli")
  if [ "$a" -lt 3 ] && [ "$b" -lt 3 ] && mkdir /work/exp/wrist/lock 2>/dev/null; then break; fi
done
( sleep 90; rmdir /work/exp/wrist/lock ) &
OMP_NUM_THREADS=1 bash /work/main/scripts/stage2_s1views/extend.sh /work/wt-s1v /work/exp/q /work/exp/s1v "$K"
