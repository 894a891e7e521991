"""Peak memory of a command, and in which of its phases: RSS sampled with its last stderr line.

    python -m tools.rss_trace [--interval 0.25] [--every 8] -- memvln-export --ckpt CK --out B --int8

Runs the command, samples the resident set (anonymous and file-backed, /proc/PID/status, the
process and its direct children) every --interval seconds, and pairs each sample with the last
line the command wrote on stderr (memvln-export's progress lines name its phases). Prints every
--every-th sample on stderr (the command's own stderr is passed through, timestamped) and ends
with ONE JSON line on stdout: the command's exit status, the peak and the phase it fell in.
Linux only (/proc).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

FIELDS = ("RssAnon", "RssFile")


def rss_mib(pid: int) -> dict[str, int]:
    """RssAnon / RssFile of `pid` and its direct children, MiB (0 for a process that is gone)."""
    total = dict.fromkeys(FIELDS, 0)
    pids = [pid]
    with contextlib.suppress(OSError):  # gone, or no children file: the process alone
        pids += [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    for p in pids:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                key = line.split(":", 1)[0]
                if key in total:
                    total[key] += int(line.split()[1]) // 1024
        except OSError:
            continue
    return total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--interval", type=float, default=0.25, help="seconds between samples")
    parser.add_argument("--every", type=int, default=8, help="print every N-th sample")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARGS...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command or args.interval <= 0 or args.every < 1:
        print(
            "rss_trace: expected -- COMMAND ARGS..., --interval > 0 and --every >= 1",
            file=sys.stderr,
        )
        return 2
    t0 = time.monotonic()
    try:
        proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    except OSError as exc:
        print(f"rss_trace: cannot run {command[0]!r}: {exc.strerror}", file=sys.stderr)
        return 2
    phase = [""]

    def relay() -> None:
        for line in proc.stderr:
            phase[0] = line.strip()
            sys.stderr.write(f"[{time.monotonic() - t0:8.1f}] {line}")

    reader = threading.Thread(target=relay, daemon=True)
    reader.start()
    peak = {"total_mib": 0, "anon_mib": 0, "file_mib": 0, "t_s": 0.0, "phase": ""}
    n = 0
    while proc.poll() is None:
        r = rss_mib(proc.pid)
        t, total = time.monotonic() - t0, r["RssAnon"] + r["RssFile"]
        if total > peak["total_mib"]:
            peak = {"total_mib": total, "anon_mib": r["RssAnon"], "file_mib": r["RssFile"],
                    "t_s": round(t, 1), "phase": phase[0]}  # fmt: skip
        if n % args.every == 0:
            print(f"rss_trace {t:8.1f}s anon {r['RssAnon']:6d} file {r['RssFile']:6d} MiB | "
                  f"{phase[0][:80]}", file=sys.stderr)  # fmt: skip
        n += 1
        time.sleep(args.interval)
    reader.join(timeout=5)
    out = {"rc": proc.returncode, "seconds": round(time.monotonic() - t0, 1), "samples": n, **peak}
    print(json.dumps({"command": command, **out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
