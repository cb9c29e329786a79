"""meshio side of the tavr-deck write-speed benchmark (benches/write_speed.rs).

usage: python meshio_write.py DECK.inp OUT.inp RUNS

Reads DECK.inp with meshio's Abaqus reader (not timed), then times meshio.write(..., file_format="abaqus")
RUNS times and prints the best wall time in seconds on stdout.
"""

import sys
import time

import meshio


def main() -> None:
    deck, out, runs = sys.argv[1], sys.argv[2], int(sys.argv[3])
    mesh = meshio.read(deck, file_format="abaqus")
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        meshio.write(out, mesh, file_format="abaqus")
        best = min(best, time.perf_counter() - t0)
    print(f"{best:.6f}")


if __name__ == "__main__":
    main()
