#!/usr/bin/env bash
# Refuse, with what to do, when the folder that will hold the virtual environment (and pip's temporary
# downloads) has less free space than the install needs. Usage: check-disk.sh DIR MIN_GB
set -u
dir=${1:-.}; need_gb=${2:-7}
avail_kb=$(df -Pk "$dir" 2>/dev/null | awk 'NR == 2 {print $4}')
if [ -z "$avail_kb" ]; then echo "could not read free space of $dir (df failed); installing anyway" >&2; exit 0; fi
tmp=${TMPDIR:-/tmp}
tmp_kb=$(df -Pk "$tmp" 2>/dev/null | awk 'NR == 2 {print $4}')
need_kb=$((need_gb * 1024 * 1024))
if [ "$avail_kb" -lt "$need_kb" ]; then
  echo "only $((avail_kb / 1024)) MB free in $(cd "$dir" && pwd); the install (torch's CUDA build with lerobot) needs about ${need_gb} GB." >&2
  echo "free space there (or set MIN_FREE_GB=N to try with less) and run make again" >&2
  exit 1
fi
if [ -n "$tmp_kb" ] && [ "$tmp_kb" -lt $((1024 * 1024)) ]; then
  echo "only $((tmp_kb / 1024)) MB free in $tmp for pip's downloads: set TMPDIR to a folder with a few GB free" >&2
  exit 1
fi
