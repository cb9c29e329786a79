#!/usr/bin/env python3
"""Writes the cohort file the shipped model's second fine-tuning trained on (MODEL.md, "More
phantoms (session 10)"): the `train_studies` of the first fine-tuning's train.json, from the
seed-1000 phantom folder (ids a-<id>), followed by every study of a second phantom folder
(ids c-<id>), with absolute ct:/truth: paths. The first run's validation studies stay out.

usage: combined_cohort.py TRAIN_DIR EXTRA_DIR EXTRA_COUNT OUT.yaml [WORK_DIR]
  e.g. combined_cohort.py cohort-train cohort-train3 200 combined.yaml
"""
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLE = os.path.join(ROOT, "fea_templates", "default-coarse")


def study(sid, folder, pid):
    return f"  - id: {sid}\n    ct: {folder}/{pid}/ct.nii.gz\n    truth: {folder}/{pid}/truth/mesh.vtu\n"


def main():
    if len(sys.argv) not in (5, 6):
        sys.exit(__doc__)
    train_dir, extra_dir = (os.path.abspath(p) for p in sys.argv[1:3])
    count, out = int(sys.argv[3]), sys.argv[4]
    work = os.path.abspath(sys.argv[5]) if len(sys.argv) == 6 else os.path.abspath(out) + ".work"
    with open(os.path.join(BUNDLE, "model", "tune1-run", "train.json")) as f:
        train = json.load(f)["train_studies"]
    studies = [study("a-" + p, train_dir, p) for p in train]
    studies += [study(f"c-phantom-{i:03d}", extra_dir, f"phantom-{i:03d}") for i in range(count)]
    with open(out, "w") as f:
        f.write(f"cohort: combined\nwork_dir: {work}\ntemplate: {BUNDLE}\nstudies:\n" + "".join(studies))
    print(f"wrote {len(studies)} studies to {out}")


if __name__ == "__main__":
    main()
