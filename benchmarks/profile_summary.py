"""Where the time goes in a jax.profiler trace: busy time per device thread and its top ops.

``jax.profiler.trace(dir, create_perfetto_trace=True)`` writes
``dir/plugins/profile/<run>/perfetto_trace.json.gz`` (Chrome trace events). This sums the
complete ("X") events by process (``/device:GPU:0``, ``/host:CPU``), thread ("XLA Ops",
"Stream #7", ...) and name, so a trace taken on a device machine comes back as a few kB of text
instead of a trace viewer session. Op names are also grouped with their numeric suffix removed
(``fusion.123`` -> ``fusion``; ``loop_add_fusion_4`` -> ``loop_add_fusion``), since XLA numbers
every instance.

  python -m benchmarks.profile_summary runs/profile            # newest trace under it
  python -m benchmarks.profile_summary trace.json.gz --top 40 --all-processes --csv ops.csv
"""

from __future__ import annotations

import argparse
import collections
import csv
import glob
import gzip
import io
import json
import os
import re
import sys
from typing import Dict, List, Tuple

_SUFFIX = re.compile(r"([._]\d+)+$")


def find_trace(path: str) -> str:
  """``path`` itself if a file, else the newest perfetto/trace json.gz under it."""
  if os.path.isfile(path):
    return path
  found = glob.glob(os.path.join(path, "**", "*.trace.json.gz"), recursive=True)
  found += glob.glob(os.path.join(path, "**", "perfetto_trace.json.gz"), recursive=True)
  if not found:
    raise FileNotFoundError(f"no *.trace.json.gz or perfetto_trace.json.gz under {path}")
  return max(found, key=os.path.getmtime)


def load_events(trace_path: str) -> List[dict]:
  opener = gzip.open if trace_path.endswith(".gz") else open
  with opener(trace_path, "rt") as f:
    d = json.load(f)
  return d["traceEvents"] if isinstance(d, dict) else d


def summarise(events: List[dict], device_only: bool = True) -> Dict[Tuple[str, str], dict]:
  """{(process, thread): {"busy_us", "span_us", "ops": Counter name->us, "groups": Counter,
  "count": Counter}} over complete events. ``device_only`` keeps processes whose name says
  GPU/TPU/device (falls back to every process when none does, e.g. a CPU trace)."""
  pname, tname = {}, {}
  for e in events:
    if e.get("ph") == "M" and e.get("name") == "process_name":
      pname[e["pid"]] = e["args"]["name"]
    elif e.get("ph") == "M" and e.get("name") == "thread_name":
      tname[(e["pid"], e.get("tid"))] = e["args"]["name"]
  xs = [e for e in events if e.get("ph") == "X" and "dur" in e]
  dev = {p for p, n in pname.items() if re.search(r"GPU|TPU|device", n, re.I)}
  if device_only and dev:
    xs = [e for e in xs if e["pid"] in dev]
  out: Dict[Tuple[str, str], dict] = {}
  for e in xs:
    k = (pname.get(e["pid"], str(e["pid"])), tname.get((e["pid"], e.get("tid")), str(e.get("tid"))))
    s = out.setdefault(
      k,
      {
        "busy_us": 0.0,
        "t0": float("inf"),
        "t1": 0.0,
        "ops": collections.Counter(),
        "groups": collections.Counter(),
        "count": collections.Counter(),
      },
    )
    d = float(e["dur"])
    s["busy_us"] += d
    s["t0"] = min(s["t0"], float(e["ts"]))
    s["t1"] = max(s["t1"], float(e["ts"]) + d)
    s["ops"][e["name"]] += d
    s["count"][e["name"]] += 1
    s["groups"][_SUFFIX.sub("", e["name"])] += d
  for s in out.values():
    s["span_us"] = s.pop("t1") - s.pop("t0")
  return out


def report(summary: Dict[Tuple[str, str], dict], top: int = 25) -> str:
  """Text: per thread (busiest first) its busy time, then top op groups and top ops."""
  lines = []
  for (proc, thread), s in sorted(summary.items(), key=lambda kv: -kv[1]["busy_us"]):
    busy = s["busy_us"]
    lines.append(
      f"== {proc} / {thread}: busy {busy / 1e3:.1f} ms over a "
      f"{s['span_us'] / 1e3:.1f} ms span, {sum(s['count'].values())} events"
    )
    for title, counter in (("groups", s["groups"]), ("ops", s["ops"])):
      lines.append(f"  top {title}:")
      for name, us in counter.most_common(top):
        n = s["count"].get(name)
        extra = f" x{n}" if n else ""
        share = 100 * us / max(busy, 1e-9)
        lines.append(f"    {us / 1e3:10.2f} ms {share:5.1f}%  {name[:110]}{extra}")
  return "\n".join(lines)


def ops_csv(summary: Dict[Tuple[str, str], dict]) -> str:
  """Every op of every thread as CSV (process, thread, group, op, calls, ms), busiest first: the
  whole table behind :func:`report`'s top lists, e.g. to count the kernels of one loop body
  (ops whose ``calls`` are a multiple of its trip count)."""
  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(["process", "thread", "group", "op", "calls", "ms"])
  for (proc, thread), s in sorted(summary.items(), key=lambda kv: -kv[1]["busy_us"]):
    for name, us in s["ops"].most_common():
      w.writerow([proc, thread, _SUFFIX.sub("", name), name, s["count"][name], f"{us / 1e3:.4f}"])
  return buf.getvalue()


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m benchmarks.profile_summary",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  p.add_argument("trace", help="a trace .json.gz, or a jax.profiler log dir")
  p.add_argument("--top", type=int, default=25)
  p.add_argument("--all-processes", action="store_true", help="host threads too")
  p.add_argument("--csv", default=None, metavar="FILE", help="also write every op (ops_csv)")
  args = p.parse_args(argv)
  path = find_trace(args.trace)
  print(f"trace: {path}")
  summary = summarise(load_events(path), device_only=not args.all_processes)
  print(report(summary, args.top))
  if args.csv:
    with open(args.csv, "w") as f:
      f.write(ops_csv(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())
