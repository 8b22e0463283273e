#!/usr/bin/env python3
"""Prints the tile URIs the latency benchmark requests (bench/ingest/tile_load.rs):
every tile of every zoom level and channel, at most 48 per level and channel.
Usage: tiles.py BASE_URL TRIP_ID TOKEN > uris"""
import json, sys, urllib.request

base, trip, token = sys.argv[1], int(sys.argv[2]), sys.argv[3]
req = urllib.request.Request(f"{base}/api/v1/trips/{trip}", headers={"Authorization": f"Bearer {token}"})
meta = json.load(urllib.request.urlopen(req))
g = meta["tiles"]
zmax, frames = g["zmax"], g["stft_frames"]
for z in range(zmax + 1):
    per_tile = 256 * 2 ** (zmax - z)
    n = -(-frames // per_tile)
    for ch in range(len(meta["channels"])):
        for x in range(min(n, 48)):
            print(f"/api/v1/trips/{trip}/channels/{ch}/tiles/{z}/{x}.png")
