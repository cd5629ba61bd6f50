"""Faults: each hostile or broken client of the real-time contract against the service, with its figure.

What it measures: `planner-service serve` (default settings, the embedded demo checkpoint unless --checkpoint,
or a running server with --url and --server-pid) under one fault at a time. For the resource attacks the
server's RSS is sampled every 50 ms (figure: peak growth over the RSS just before the attack; goal <= 100 MB),
readiness is probed every 100 ms throughout (goal: ready all the time) and one good /v1/plan is sent in the
middle of the attack (goal: 200). The attacks:
- slowloris: 40 connections trickling header bytes (one every 0.5 s): closed by the header timeout;
- stalled bodies: 40 requests of 31 MB, one byte short of their Content-Length: refused 503 busy at once past
  the body budget, the rest answered 503 at their deadline and closed;
- PNG bombs: one request of 24 valid 16-bit 8192x8192 PNGs (~400 KB each): 422 image_too_large from the headers;
- tiny parts: one multipart body of 500,000 one-byte parts (~26 MB): 413 at the part limit;
Then the contract's other figures, each one request or a few: a streaming request with timeout_ms 50 (answer
time, never a late 200), 5 clients hanging up after 0.3 s (plans computed for them), a JPEG with corrupt entropy
data (400 undecodable), strict input and bearer parsing, 57 invalid streaming frames (sessions created), the
retry of a streaming frame that got 503 (not 409), OIP `GET /v2` with tritonclient, and the exit status after
SIGTERM (0 after a clean drain).

    .venv/bin/python -m benchmarks.faults [--only slowloris stalled bombs parts] [--save]
Results: benchmarks/results/faults-cpu.{json,md} with --save (or --out DIR). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np

from benchmarks.common import add_output_flags, md_table, result_name, write_results
from benchmarks.load import BOUNDARY, multipart, rss_mb, scrape, start_server
from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS

EGO = sample_ego_states()
HEADERS = {"content-type": f"multipart/form-data; boundary={BOUNDARY}"}


def answered(samples: dict[str, float], code: int) -> float:
    """planner_requests_total of one HTTP status, summed over handlers and methods."""
    return sum(v for k, v in samples.items() if k.startswith("planner_requests_total{") and f'code="{code}"' in k)


class Watch:
    """During an attack: the server's RSS every 50 ms and its readiness every 100 ms."""

    def __init__(self, url: str, pid: int | None):
        self.url, self.pid, self.rss, self.ready = url, pid, [], []
        self._stop = threading.Event()

    def __enter__(self):
        self.base = rss_mb(self.pid) if self.pid else float("nan")
        self._threads = [threading.Thread(target=self._rss, daemon=True), threading.Thread(target=self._ready,
                                                                                             daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        for t in self._threads:
            t.join(5)

    def _rss(self):
        while not self._stop.wait(0.05):
            if self.pid:
                self.rss.append(rss_mb(self.pid))

    def _ready(self):
        with httpx.Client(timeout=2) as c:
            while not self._stop.wait(0.1):
                try:
                    self.ready.append(c.get(self.url + "/v2/health/ready").status_code == 200)
                except httpx.HTTPError:
                    self.ready.append(False)

    def figures(self) -> dict:
        return {"rss_base_mb": round(self.base, 1), "rss_peak_growth_mb": round(max(self.rss, default=self.base)
                                                                                - self.base, 1),
                "ready_fraction": sum(self.ready) / max(1, len(self.ready)), "ready_probes": len(self.ready)}


def good_plan(url: str, plan_body: bytes, timeout_ms: float) -> dict:
    t0 = time.perf_counter()
    try:
        r = httpx.post(url + "/v1/plan", content=plan_body, timeout=30,
                       headers={**HEADERS, "x-request-timeout-ms": f"{timeout_ms:g}"})
        status = r.status_code if r.status_code == 200 else f"{r.status_code} {r.json()['error']['code']}"
    except httpx.HTTPError as exc:
        status = f"transport {type(exc).__name__}"
    return {"status": status, "ms": round((time.perf_counter() - t0) * 1e3, 1)}


def connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=30)


def read_status(sock: socket.socket, timeout: float) -> tuple[str, float]:
    """(first response line's status code or 'closed' / 'timeout', seconds until then)."""
    sock.settimeout(timeout)
    t0, data = time.perf_counter(), b""
    try:
        while b"\r\n" not in data:
            chunk = sock.recv(4096)
            if not chunk:
                return "closed", time.perf_counter() - t0
            data += chunk
    except (socket.timeout, TimeoutError):
        return "timeout", time.perf_counter() - t0
    except ConnectionError:
        return "reset", time.perf_counter() - t0
    line = data.split(b"\r\n", 1)[0].decode("latin-1")
    body = data.split(b"\r\n\r\n", 1)[1] if b"\r\n\r\n" in data else b""
    code = line.split()[1]
    try:
        code += " " + json.loads(body)["error"]["code"]
    except (ValueError, KeyError, TypeError):
        pass
    return code, time.perf_counter() - t0


def counts(xs) -> dict:
    out: dict[str, int] = {}
    for x in xs:
        out[str(x)] = out.get(str(x), 0) + 1
    return out


# -- resource attacks ----------------------------------------------------------------------------------------

def slowloris(url, pid, plan_body, args) -> dict:
    socks = [connect(url) for _ in range(40)]
    head = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data\r\nX-Slow: " + b"a" * 200
    stop = threading.Event()

    def trickle(sock):
        for byte in head:
            if stop.is_set():
                return
            try:
                sock.send(bytes([byte]))
            except OSError:
                return
            time.sleep(0.5)

    with Watch(url, pid) as w, ThreadPoolExecutor(80) as pool:
        for s in socks:
            pool.submit(trickle, s)
        time.sleep(1.0)
        good = good_plan(url, plan_body, args.good_timeout_ms)
        answers = list(pool.map(lambda s: read_status(s, 60), socks))
        stop.set()
    for s in socks:
        s.close()
    return {"connections": 40, "answers": counts(a for a, _ in answers),
            "closed_after_s_max": round(max(t for _, t in answers), 2), "good_plan": good, **w.figures()}


def stalled(url, pid, plan_body, args) -> dict:
    size = 31 * 2**20
    data = b"x" * size
    head = (f"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
            f"Content-Length: {size + 1}\r\n\r\n").encode()

    def attack(_):
        s = connect(url)
        try:
            s.sendall(head)
            s.sendall(data)  # one byte short of the declared length: the body never ends
        except OSError:
            pass
        return s

    with Watch(url, pid) as w, ThreadPoolExecutor(40) as pool:
        socks = list(pool.map(attack, range(40)))
        good = good_plan(url, plan_body, args.good_timeout_ms)
        answers = list(pool.map(lambda s: read_status(s, 60), socks))
        time.sleep(0.5)
    for s in socks:
        s.close()
    return {"requests": 40, "body_mb": 31, "answers": counts(a for a, _ in answers),
            "answered_after_s_max": round(max(t for _, t in answers), 2), "good_plan": good, **w.figures()}


def png_bomb(w: int = 8192, h: int = 8192) -> bytes:
    """A valid 16-bit RGB PNG of zeros, compressed row by row (never held decoded here)."""
    crc = lambda kind, payload: zlib.crc32(kind + payload).to_bytes(4, "big")  # noqa: E731
    chunk = lambda kind, payload: len(payload).to_bytes(4, "big") + kind + payload + crc(kind, payload)  # noqa: E731
    comp, row, idat = zlib.compressobj(9), bytes(1 + w * 6), []
    for _ in range(h):
        idat.append(comp.compress(row))
    idat.append(comp.flush())
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([16, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(idat)) + chunk(b"IEND", b"")


def bombs(url, pid, plan_body, args) -> dict:
    bomb = png_bomb()
    keys = [f"{c}_{t}" for t in range(4) for c in CAMERAS]
    body = multipart({"ego_states": EGO}, {k: bomb for k in keys}).replace(b"image/jpeg", b"image/png")
    with Watch(url, pid) as w:
        t0 = time.perf_counter()
        r = httpx.post(url + "/v1/plan", content=body, headers=HEADERS, timeout=60)
        ms = (time.perf_counter() - t0) * 1e3
        good = good_plan(url, plan_body, args.good_timeout_ms)
    err = r.json().get("error", {})
    return {"images": 24, "bomb_kb": round(len(bomb) / 1e3, 1), "status": f"{r.status_code} {err.get('code')}",
            "answer_ms": round(ms, 1), "message": err.get("message"), "good_plan": good, **w.figures()}


def tiny_parts(url, pid, plan_body, args) -> dict:
    body = b"".join(b'--B\r\nContent-Disposition: form-data; name="%d"\r\n\r\n1\r\n' % i for i in range(500_000))
    body += b"--B--\r\n"
    with Watch(url, pid) as w:
        t0 = time.perf_counter()
        r = httpx.post(url + "/v1/plan", content=body, timeout=60,
                       headers={"content-type": "multipart/form-data; boundary=B"})
        ms = (time.perf_counter() - t0) * 1e3
        good = good_plan(url, plan_body, args.good_timeout_ms)
    err = r.json().get("error", {})
    return {"parts": 500_000, "body_mb": round(len(body) / 1e6, 1), "status": f"{r.status_code} {err.get('code')}",
            "answer_ms": round(ms, 1), "message": err.get("message"), "good_plan": good, **w.figures()}


# -- the contract's other figures ----------------------------------------------------------------------------

def contract_checks(url, pid, plan_body, images, frames) -> dict:
    out = {}
    run = int(time.time())
    with httpx.Client(base_url=url, timeout=30) as c:
        def stream(vid, req, imgs=frames, headers=None):
            return c.post(f"/v1/vehicles/{vid}-{run}/plan", files=[
                ("request", ("r.json", json.dumps(req).encode(), "application/json"))] + [
                (k, (f"{k}.jpg", v, "image/jpeg")) for k, v in imgs.items()], headers=headers or {})

        t0 = time.perf_counter()
        r = stream("short", {"timestamp": 1.0, "ego_state": EGO[0], "timeout_ms": 50})
        out["stream_timeout_50ms"] = {"status": f"{r.status_code} {r.json().get('error', {}).get('code', '')}",
                                      "answer_ms": round((time.perf_counter() - t0) * 1e3, 1)}

        before = scrape(url)

        def hang_up(i):
            s = connect(url)
            head = (f"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
                    f"X-Request-Timeout-Ms: 10000\r\nContent-Length: {len(plan_body)}\r\n\r\n").encode()
            s.sendall(head + plan_body)
            time.sleep(0.3)
            s.close()

        with ThreadPoolExecutor(5) as pool:
            list(pool.map(hang_up, range(5)))
        time.sleep(3)
        after = scrape(url)
        out["hung_up_clients"] = {"clients": 5, "plans_computed": int(after.get("planner_batch_size_count", 0)
                                                                      - before.get("planner_batch_size_count", 0)),
                                  "answered_499": int(answered(after, 499) - answered(before, 499))}

        # JPEG has no checksum: only corruption that breaks the entropy coding can be seen (libjpeg reports it as
        # a warning); this seed's does, as most random corruption does.
        good = sample_images(history=1)["front_0"]
        bad = bytearray(good)
        sos, rng = good.index(b"\xff\xda"), np.random.default_rng(1)
        for i in rng.integers(sos + 200, len(good) - 100, 50):
            if bad[i] != 0xFF and bad[i - 1] != 0xFF:
                bad[i] = int(rng.integers(0, 127))
        r = c.post("/v1/plan", files=[("request", ("r.json", json.dumps({"ego_states": EGO}).encode(),
                                                   "application/json"))] +
                   [(k, (k, bytes(bad) if k == "front_2" else v, "image/jpeg")) for k, v in images.items()])
        err = r.json().get("error", {})
        out["corrupt_jpeg"] = {"status": f"{r.status_code} {err.get('code')}", "camera": err.get("camera"),
                               "frame": err.get("frame")}

        strict = {}
        for name, ego in (("velocity '8.0'", {**EGO[0], "velocity": ["8.0", 0.0]}),
                          ("acceleration true", {**EGO[0], "acceleration": [True, 0.0]})):
            r = stream("strict", {"timestamp": 1.0, "ego_state": ego})
            strict[name] = f"{r.status_code} {r.json()['error'].get('field')}"
        r = stream("strict", {"timestamp": 1.0, "ego_state": EGO[0], "seed": "7"})
        strict["seed '7'"] = f"{r.status_code} {r.json()['error'].get('field')}"
        out["strict_numbers"] = strict

        sessions_before = scrape(url).get("planner_active_sessions", 0)
        for i in range(57):
            stream(f"invalid-{i}", {"timestamp": 1.0, "ego_state": EGO[0]}, {**frames, "front": b"junk"})
        out["invalid_frames_57"] = {"sessions_created": int(scrape(url).get("planner_active_sessions", 0)
                                                            - sessions_before)}
        r1 = stream("retry", {"timestamp": 1.0, "ego_state": EGO[0]}, headers={"X-Request-Timeout-Ms": "1"})
        r2 = stream("retry", {"timestamp": 1.0, "ego_state": EGO[0]}, headers={"X-Request-Timeout-Ms": "10000"})
        out["retry_after_503"] = {"first": f"{r1.status_code} {r1.json().get('error', {}).get('code', '')}",
                                  "retry": r2.status_code}

        r = c.get("/v2")
        out["oip_server_metadata"] = {"status": r.status_code, "body": r.json()}
        try:
            import tritonclient.http as tc

            client = tc.InferenceServerClient(url.removeprefix("http://"))
            out["oip_server_metadata"]["tritonclient"] = client.get_server_metadata()["name"]
            client.close()
        except ImportError:
            out["oip_server_metadata"]["tritonclient"] = "not installed"
    return out


def bearer_checks(args) -> dict:
    """A second server with a token: which Authorization values it accepts."""
    args.env = {"PLANNER_API_TOKEN": "t0ken", "PLANNER_WARMUP_ITERS": "0"}
    proc, url = start_server(args, env=args.env)
    try:
        return {v: httpx.get(url + "/v1/model", headers={"Authorization": v}).status_code
                for v in ("Bearer t0ken", "Bearer  t0ken", "Bearer t0ken x", "bearer t0ken", "Basic t0ken")}
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)


ATTACKS = {"slowloris": slowloris, "stalled": stalled, "bombs": bombs, "parts": tiny_parts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=[*ATTACKS, "contract", "bearer"], default=None)
    ap.add_argument("--good-timeout-ms", type=float, default=2000.0, help="deadline of the good plan meanwhile")
    ap.add_argument("--queue", type=int, default=8)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"])
    ap.add_argument("--url", default=None, help="a running server instead of starting one")
    ap.add_argument("--server-pid", type=int, default=None, help="with --url: its pid, for RSS")
    add_output_flags(ap)
    args = ap.parse_args()
    chosen = args.only or [*ATTACKS, "contract", "bearer"]

    images = sample_images()
    frames = {c: images[f"{c}_3"] for c in CAMERAS}
    plan_body = multipart({"ego_states": EGO}, images)
    proc, url = (None, args.url.rstrip("/")) if args.url else start_server(args)
    pid = proc.pid if proc else args.server_pid
    results: dict = {}
    try:
        for name in chosen:
            if name in ATTACKS:
                for _ in range(3):  # warm: the allocator's pools are grown by plans, not by the attack
                    good_plan(url, plan_body, args.good_timeout_ms)
                results[name] = ATTACKS[name](url, pid, plan_body, args)
                print(f"{name}: {json.dumps(results[name])}", flush=True)
        if "contract" in chosen:
            results["contract"] = contract_checks(url, pid, plan_body, images, frames)
            print(f"contract: {json.dumps(results['contract'])}", flush=True)
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            results["exit_status_after_sigterm"] = proc.wait(60)
    if "bearer" in chosen:
        results["bearer"] = bearer_checks(args)
    rows = [[name, r.get("answers", r.get("status")), r.get("rss_peak_growth_mb"), f"{r.get('ready_fraction', 0):.0%}",
             r["good_plan"]["status"], r.get("answer_ms", r.get("closed_after_s_max", r.get("answered_after_s_max")))]
            for name, r in results.items() if name in ATTACKS]
    md = (f"# Faults ({os.cpu_count()} cores)\n\nServer: `planner-service serve`, default settings. RSS growth = peak "
          f"over the RSS before the attack (goal <= 100 MB); ready = share of readiness probes answered 200 "
          f"during it; good plan = one /v1/plan sent meanwhile (X-Request-Timeout-Ms {args.good_timeout_ms:g}).\n\n"
          + md_table(["attack", "answers", "RSS growth MB", "ready", "good plan", "answer ms / s until closed"], rows)
          + "\n\nContract figures:\n\n```json\n" + json.dumps(
              {k: v for k, v in results.items() if k not in ATTACKS}, indent=2) + "\n```\n")
    write_results(result_name("faults", "cpu", "demo" if args.checkpoint is None else None, args.dtype), results, md, args)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
