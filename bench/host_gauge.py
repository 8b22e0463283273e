"""How much of the two cores the host gives a benchmark now: the same CPU-bound loop
alone, then twice at once. The loop takes about 0.33 s alone on a quiet development
machine; the second figure is ~1.0x its first when both cores are ours, up to 2.0x
when one is taken. Printed beside a benchmark's figures, since a shared host's speed
varies by up to 2x from one hour to the next."""
import subprocess
import sys
import time

loop = [sys.executable, "-c", "sum(i * i for i in range(6_000_000))"]
t = time.perf_counter()
subprocess.run(loop, check=True)
one = time.perf_counter() - t
t = time.perf_counter()
for p in [subprocess.Popen(loop) for _ in range(2)]:
    p.wait()
two = time.perf_counter() - t
print(f"host gauge: a CPU loop takes {one:.2f} s alone, {two:.2f} s twice at once "
      f"({two / one:.2f}x; 1.0 = both cores free; 0.33 s alone on a quiet host)")
