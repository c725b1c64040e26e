#!/usr/bin/env python3
"""Simulated annotators for a `ptp-calib demo` run, for the README's evaluation example.

A frontier is truly *bad* when the room beyond it (demo_truth.json) is not the room the question
is about. Each simulated annotator reports the truth but flips it with their own error rate
(seeded), so agreement is high but not perfect. Writes a labels CSV (SPEC section 5) to stdout.

    scripts/simulate_annotators.py RUN [--seed 1] [--annotator ana:0.08 --annotator ben:0.12]
"""
import argparse, csv, json, os, random, sys

ap = argparse.ArgumentParser()
ap.add_argument("run")
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--annotator", action="append", default=None, help="NAME:ERROR_RATE")
args = ap.parse_args()
annotators = [(a.split(":")[0], float(a.split(":")[1])) for a in (args.annotator or ["ana:0.08", "ben:0.12"])]
rng = random.Random(args.seed)
out = csv.writer(sys.stdout, lineterminator="\n")
out.writerow(["episode_id", "step", "frontier", "annotator", "label"])
root = os.path.join(args.run, "episodes")
for ep in sorted(os.listdir(root)):
    episode = json.load(open(os.path.join(root, ep, "episode.json")))
    truth = json.load(open(os.path.join(root, ep, "demo_truth.json")))
    beyond = {t["step"]: t["beyond"] for t in truth["steps"]}
    for step in episode["steps"]:
        for i, f in enumerate(step["frontiers"]):
            bad = beyond[step["step"]][i] != truth["target_room"]
            for name, err in annotators:
                said = (not bad) if rng.random() < err else bad
                out.writerow([ep, step["step"], f["id"], name, "bad" if said else "not_bad"])
