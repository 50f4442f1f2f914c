"""Download today's recordings (MCAP, optionally CSV) from the operator server, resuming broken downloads.

A file already partly in ``--out`` is continued with an HTTP Range request from where it
stopped; a complete one is skipped. The recording still being written is skipped (the
server refuses it until its run has ended). ``--all`` takes every recording, not only
today's. Needs a viewer or operator token (``--token`` or ``$SCOOTERDECK_VIEWER_TOKEN`` /
``$SCOOTERDECK_OPERATOR_TOKEN``). Example::

    python examples/download_logs.py --url http://127.0.0.1:8000 --out ./logs --csv
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
from pathlib import Path
from typing import Any

import httpx


def is_today(log: dict[str, Any], today: dt.date) -> bool:
    """By the run's start time, else by the date its name starts with (``YYYYMMDD-...``)."""
    start = log.get("start_time")
    if isinstance(start, str):
        try:
            return dt.datetime.fromisoformat(start).astimezone().date() == today
        except ValueError:
            pass
    return str(log["name"]).startswith(today.strftime("%Y%m%d"))


def fetch(client: httpx.Client, url: str, target: Path, size: int | None) -> str:
    """Download ``url`` into ``target``, resuming a partial file; returns what was done."""
    have = target.stat().st_size if target.exists() else 0
    if size is not None and have == size:
        return "already complete"
    headers = {"Range": f"bytes={have}-"} if have else {}
    with client.stream("GET", url, headers=headers) as r:
        if r.status_code == 416:  # nothing left to fetch
            return "already complete"
        if r.status_code not in (200, 206):
            r.read()
            return f"refused: HTTP {r.status_code} {r.text}"
        mode = "ab" if r.status_code == 206 else "wb"  # 200: the server sent it whole
        with target.open(mode) as f:
            for chunk in r.iter_bytes(1 << 16):
                f.write(chunk)
    return f"resumed at byte {have}" if mode == "ab" else "downloaded"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default %(default)s)")
    parser.add_argument("--token", default=os.environ.get("SCOOTERDECK_VIEWER_TOKEN")
                        or os.environ.get("SCOOTERDECK_OPERATOR_TOKEN"),
                        help="viewer or operator token (default from the environment)")
    parser.add_argument("--out", type=Path, default=Path("logs"), help="directory to write (default ./logs)")
    parser.add_argument("--csv", action="store_true", help="also fetch each run as CSV")
    parser.add_argument("--all", action="store_true", help="every recording, not only today's")
    args = parser.parse_args(argv)
    if not args.token:
        parser.error("no token: give --token or set SCOOTERDECK_VIEWER_TOKEN")
    args.out.mkdir(parents=True, exist_ok=True)
    today = dt.date.today()
    with httpx.Client(base_url=args.url, headers={"Authorization": f"Bearer {args.token}"}, timeout=30) as client:
        r = client.get("/api/logs")
        if r.status_code != 200:
            print(f"cannot list the logs: HTTP {r.status_code} {r.text}")
            return 1
        logs = [e for e in r.json()["logs"] if args.all or is_today(e, today)]
        if not logs:
            print("no recordings" + ("" if args.all else " from today"))
        for log in logs:
            name = log["name"]
            if log["active"]:
                print(f"{name}: still recording, skipped")
                continue
            print(f"{name}.mcap: {fetch(client, f'/api/logs/{name}', args.out / f'{name}.mcap', log['size_bytes'])}")
            if args.csv:
                print(f"{name}.csv: {fetch(client, f'/api/logs/{name}/csv', args.out / f'{name}.csv', None)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
