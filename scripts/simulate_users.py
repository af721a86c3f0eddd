"""Simulated users for ``make demo``: RecSim users (frozen interests) ask a running
``flair-rec serve`` for slates, click by RecSim's choice model and send their clicks back
(``POST /v1/feedback``). Prints the greedy bundle's exact on-policy value on the users'
states (the truth the joined log's estimates are compared with).

    python scripts/simulate_users.py --url http://127.0.0.1:8000 --bundle BUNDLE \\
        --catalog items.parquet --users 2000
"""

from __future__ import annotations

import argparse
import sys
import time

import httpx
import numpy as np

from flair_rec.envs.recsim import RecSimVectorEnv
from flair_rec.serving import Recommender


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", required=True)
    parser.add_argument("--bundle", required=True)
    parser.add_argument("--catalog", required=True)
    parser.add_argument("--users", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    recommender = Recommender(args.bundle)
    m = recommender.manifest.m
    env = RecSimVectorEnv(num_envs=args.users, catalog_path=args.catalog, slate_size=m,
                          freeze_interests=True)
    states, _ = env.reset(seed=args.seed)  # (users, S): each user's interests
    model, rng = env.model, np.random.default_rng(args.seed)
    client = httpx.Client(base_url=args.url, timeout=30.0)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the server is starting
        try:
            if client.get("/readyz").status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    clicks_sent = 0
    for start in range(0, args.users, args.batch):
        rows = states[start:start + args.batch]
        out = client.post("/v1/recommend", json={"states": rows.tolist()}).raise_for_status()
        out = out.json()
        slates = recommender.positions(np.asarray(out["items"], dtype=np.int64))
        probs, _ = model.choice_probabilities(rows, slates)  # (B, m) P(click position j)
        u = rng.random(len(rows))
        position = (u[:, None] < np.cumsum(probs, axis=1)).argmax(axis=1)
        events = []
        for b, request_id in enumerate(out["request_id"]):
            clicks = [0] * m
            if u[b] < probs[b].sum():
                clicks[position[b]] = 1
                clicks_sent += 1
            events.append({"request_id": request_id, "clicks": clicks})
        client.post("/v1/feedback", json={"feedback": events}).raise_for_status()
    greedy = recommender.recommend(states, m).item_positions
    on_policy = float(model.expected_reward(states, greedy).mean())
    print(f"{args.users} slates served, {clicks_sent} clicked; the greedy bundle's exact "
          f"on-policy value on these users: {on_policy:.4f}", file=sys.stderr)
    print(f"{on_policy:.6f}")


if __name__ == "__main__":
    main()
