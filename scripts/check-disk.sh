#!/usr/bin/env bash
# Fails with a clear message when the file system holding PATH has less than NEED_GIB GiB free,
# before a large install that would otherwise stop half-way with pip's "[Errno 28] No space left
# on device". Always prints the free space, so a CI log shows it.
# Usage: scripts/check-disk.sh NEED_GIB PATH WHAT
set -euo pipefail
NEED=${1:?usage: scripts/check-disk.sh NEED_GIB PATH WHAT}
WHERE=${2:?usage: scripts/check-disk.sh NEED_GIB PATH WHAT}
WHAT=${3:?usage: scripts/check-disk.sh NEED_GIB PATH WHAT}
# the nearest directory that exists (PATH may be a virtualenv not created yet)
while [ ! -d "$WHERE" ]; do WHERE=$(dirname "$WHERE"); done
# free space for an unprivileged user, in KiB (POSIX output: one line per file system)
free_kib=$(df -Pk "$WHERE" | awk 'NR == 2 { print $4 }')
free_gib=$(awk -v k="$free_kib" 'BEGIN { printf "%.1f", k / 1048576 }')
echo "[disk] $free_gib GiB free on $(df -P "$WHERE" | awk 'NR == 2 { print $6 }') for $WHAT (needs $NEED GiB)"
if [ "$free_kib" -lt $((NEED * 1048576)) ]; then
  echo "[disk] not enough space for $WHAT: $free_gib GiB free at $WHERE, $NEED GiB needed." >&2
  echo "[disk] free some space (old clones, target/ directories, virtualenvs) and run again." >&2
  exit 1
fi
