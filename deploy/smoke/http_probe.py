"""Smoke probe: GET paths of the controller's metrics/health server and report them.

    python http_probe.py http://127.0.0.1:9108 /health /readyz ?/ready ?/metrics

A plain path must answer 200 (retried for up to 30 s: readiness needs the plant link and a
few cycles); a path with a leading '?' is only reported. One line per path; exit 1 when a
required path did not answer 200.
"""

from __future__ import annotations

import sys
import time
import urllib.error
import urllib.request


def get(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=3) as r:
            return r.status, r.read(4096).decode(errors="replace")
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(4096).decode(errors="replace")
    except OSError as exc:
        return 0, str(exc)


def summary(path: str, body: str) -> str:
    if path == "/metrics":  # a few of the service's own series, not the whole exposition
        lines = [ln for ln in body.splitlines() if ln and not ln.startswith("#")]
        return "; ".join(lines[:4]) + (f"; ... ({len(lines)} samples)" if len(lines) > 4 else "")
    return " ".join(body.split())[:160]


def main(argv: list[str]) -> int:
    base, paths = argv[1].rstrip("/"), argv[2:]
    ok = True
    for spec in paths:
        required = not spec.startswith("?")
        path = spec.lstrip("?")
        deadline = time.monotonic() + (30 if required else 0)
        while True:
            status, body = get(base + path)
            if status == 200 or time.monotonic() >= deadline:
                break
            time.sleep(1)
        tag = "" if required else " (informational)"
        print(f"GET {path} -> {status or 'no answer'}{tag}: {summary(path, body)}")
        ok = ok and (status == 200 or not required)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
