#!/usr/bin/env python3
"""Submits a study and probes the API while it runs (bench/study/run).
Usage: probe.py BASE_URL TOKEN STUDY.json [POLL_S]
Prints: the wall time from submission to the table (as the client saw it, and by the
server's clock from the study's creation to its table), the latency of GET
/api/v1/studies/{id} and of GET /api/v1/simulations/{first case} polled every POLL_S
(default 0.1 s) while the cases run (p50, p95), and the reduce job's own run time."""
import json, sys, time, urllib.request
from datetime import datetime

base, token, path = sys.argv[1], sys.argv[2], sys.argv[3]
poll_s = float(sys.argv[4]) if len(sys.argv) > 4 else 0.1
H = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}

def call(method, url, body=None):
    req = urllib.request.Request(base + url, method=method, headers=H,
                                 data=None if body is None else json.dumps(body).encode())
    t = time.perf_counter()
    with urllib.request.urlopen(req, timeout=30) as r:
        out = json.load(r)
    return out, time.perf_counter() - t

study = json.load(open(path))
t0 = time.perf_counter()
v, _ = call("POST", "/api/v1/studies", study)
sid = v["id"]
lat_study, lat_sim = [], []
first_sim = None
while True:
    v, dt = call("GET", f"/api/v1/studies/{sid}")
    if v["state"] == "done":
        break
    if v["state"] == "cancelled":
        sys.exit("cancelled")
    running = v["cases"]["running"] + v["cases"]["queued"] > 0
    if running:
        lat_study.append(dt)
        # The study's cases are simulations with consecutive ids after the study's submission.
        if first_sim is None:
            first_sim = 1
        _, dt2 = call("GET", f"/api/v1/simulations/{first_sim}")
        lat_sim.append(dt2)
    time.sleep(poll_s)
wall = time.perf_counter() - t0
job, _ = call("GET", f"/api/v1/jobs/{v['reduce_job_id']}")
reduce_s = (datetime.fromisoformat(job["finalized_at"].replace("Z", "+00:00"))
            - datetime.fromisoformat(job["attempted_at"].replace("Z", "+00:00"))).total_seconds()

def q(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * (len(xs) - 1) + 0.5))] * 1e3 if xs else float("nan")

ts = lambda x: datetime.fromisoformat(x.replace("Z", "+00:00"))
# The server's own clock: the study's creation to its table (no polling granularity).
server_wall = (ts(v["finished_at"]) - ts(v["created_at"])).total_seconds()
print(json.dumps({"cases": v["n_cases"], "failed": v["cases"]["failed"], "wall_s": wall,
                  "server_wall_s": server_wall,
                  "study_get_p50_ms": q(lat_study, 0.5), "study_get_p95_ms": q(lat_study, 0.95),
                  "simulation_get_p50_ms": q(lat_sim, 0.5), "simulation_get_p95_ms": q(lat_sim, 0.95),
                  "probes": len(lat_study), "reduce_s": reduce_s}))
