#!/usr/bin/env bash
# Follow a running experiments/gpu_session.sh for up to $1 seconds (default 540): progress lines, then the
# latest line of every log, and a copy of the results under $OUT when that is set (the device tool's output folder).
ROOT=${ROOT:-runs/gpu-session}
LOG=${LOG:-/tmp/gpu_session.log}
end=$((SECONDS + ${1:-540}))
if [[ ! -f $LOG ]]; then  # a fresh machine (the one that ran the session was given back): say so at once
  echo "error: $LOG: no session on this machine (started on another machine, since given back?); nothing to follow" >&2
  exit 3
fi
while (( SECONDS < end )); do
  grep -qE "done \(status|FAILED" "$LOG" 2>/dev/null && break
  sleep 10
done
cat "$LOG"
for f in "$ROOT"/logs/*.log; do
  [[ -f $f ]] && printf '%s: %s\n' "$(basename "$f")" "$(tr '\r' '\n' < "$f" | grep -v '^\s*$' | grep -v warp | tail -1 | cut -c1-220)"
done
if [[ -n "${OUT:-}" ]]; then  # one archive: the device tool brings back at most 8 files
  tar czf "$OUT/session.tgz" -C "$ROOT" --exclude='*/checkpoints' --exclude='*.mcap' \
    logs results $(cd "$ROOT" && ls -d */*/done.json */eval */config.json 2>/dev/null) \
    $([[ -f $LOG ]] && echo -C "$(dirname "$LOG")" "$(basename "$LOG")") 2>/dev/null  # the session's own lines
fi
true
