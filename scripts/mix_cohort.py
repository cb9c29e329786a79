#!/usr/bin/env python3
"""Writes the cohort file the shipped model's fourth fine-tuning trained on (MODEL.md, "Realistic
and randomised phantoms"): every study of the four phantom folders, the `realistic` ones listed
twice (ids `…-r0`, `…-r1`) so that they make about half of the training steps.

    python3 scripts/mix_cohort.py PHANTOM_ROOT TEMPLATE_DIR OUT.yaml

PHANTOM_ROOT holds `def-train` (`pipeline phantom --count 40 --seed 1000`), `rand-train`
(`--appearance randomised --count 24 --seed 6000`), `real-train` (`--appearance realistic
--count 25 --seed 5000`) and `real-train2` (`--appearance realistic --count 12 --seed 5100`).
"""
import os
import sys


def main():
    root, template, out = sys.argv[1], sys.argv[2], sys.argv[3]
    lines = ["cohort: mix-train", f"work_dir: {root}/mix-work", f'template: "{template}"', "studies:"]
    for folder, tag, copies in [
        ("def-train", "def", 1),
        ("rand-train", "rand", 1),
        ("real-train", "real", 2),
        ("real-train2", "realb", 2),
    ]:
        d = os.path.join(root, folder)
        for study in sorted(p for p in os.listdir(d) if p.startswith("phantom-")):
            for r in range(copies):
                suffix = f"-r{r}" if copies > 1 else ""
                lines.append(f"  - id: {tag}-{study[8:]}{suffix}")
                lines.append(f"    ct: {d}/{study}/ct.nii.gz")
                lines.append(f"    truth: {d}/{study}/truth/mesh.vtu")
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
