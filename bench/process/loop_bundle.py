#!/usr/bin/env python3
"""Loops a float32 smw-trip/1 bundle (one WAV) to a longer recording (stdlib only).

The recording is repeated whole; each repeat's fixes follow the previous ones in time
and continue the chainage in the direction of travel, as if the car ran the section
again and again. Its content (roughness, defects, candidates per km) is the source's.
Usage: loop_bundle.py SRC_DIR OUT_DIR SECONDS
"""
import csv, json, os, shutil, struct, sys

src, out, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
os.makedirs(out, exist_ok=True)
trip = json.load(open(os.path.join(src, "trip.json")))
fs = trip["sample_rate_hz"]
wavs = sorted(f for f in os.listdir(src) if f.endswith(".wav"))
if len(wavs) != 1:
    sys.exit(f"loop_bundle: expected one WAV in {src}, found {wavs}")
raw = open(os.path.join(src, wavs[0]), "rb").read()
# RIFF chunks: find fmt and data.
pos, fmt, data = 12, None, None
while pos + 8 <= len(raw):
    cid, size = raw[pos:pos + 4], struct.unpack("<I", raw[pos + 4:pos + 8])[0]
    body = raw[pos + 8:pos + 8 + size]
    if cid == b"fmt ":
        fmt = body
    elif cid == b"data":
        data = body
    pos += 8 + size + (size & 1)
tag, nch, _, _, block, bits = struct.unpack("<HHIIHH", fmt[:16])
if bits != 32 or tag not in (3, 0xFFFE):
    sys.exit("loop_bundle: the source WAV must be float32")
frames = len(data) // block
period_s = frames / fs
n = int(seconds * fs)
rows = list(csv.DictReader(open(os.path.join(src, "position.csv"))))
km0, km1 = float(rows[0]["km"]), float(rows[-1]["km"])
step_km = km1 - km0
with open(os.path.join(out, "position.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
    w.writeheader()
    k = 0
    while k * period_s < seconds:
        for r in rows:
            t = float(r["t_s"]) + k * period_s
            if t > seconds:
                break
            if k > 0 and float(r["t_s"]) == 0.0:
                continue  # the previous repeat's last fix is at the same place
            r2 = dict(r, t_s=f"{t:.3f}", km=f"{float(r['km']) + k * step_km:.6f}")
            w.writerow(r2)
        k += 1
json.dump(trip, open(os.path.join(out, "trip.json"), "w"))
with open(os.path.join(out, "aba.wav"), "wb") as f:
    data_len = n * block
    f.write(b"RIFF" + struct.pack("<I", 4 + 8 + len(fmt) + 8 + data_len) + b"WAVE")
    f.write(b"fmt " + struct.pack("<I", len(fmt)) + fmt)
    f.write(b"data" + struct.pack("<I", data_len))
    left = data_len
    while left > 0:
        chunk = data[:min(left, len(data))]
        f.write(chunk)
        left -= len(chunk)
print(f"{out}: {n / fs:.0f} s, {nch} channels, {data_len / 1e6:.0f} MB of samples, "
      f"{k} repeats of {period_s:.1f} s")
