"""Probe: what lidar-bev's plan head lacks at small budgets (val only; 12 epochs, the selection
benchmark's rounds; the labeled clips are bench/planner.py's ``train_ids(train, budget, seed)``).

    python probe.py OUT.json full,none,detach,drop0.5,prior,prior-frozen 0.1,0.3 0 [val,test]

Variants of how the plan head is built and trained:
- full: lidar-bev as it is;
- none: the BEV embedding zeroed in the plan head (the plan reads the ego state only);
- detach: the embedding without the plan loss's gradient;
- drop<p>: dropout p on the embedding in training;
- prior: the ego branch first fitted with the ego-status MLP's recipe (300 epochs of every training
  frame, AdamW 3e-3, batch 1024), then trained on with the rest;
- prior-frozen: the same, then frozen (what ``ego_prior`` / ``lidar-bev-prior`` became).
Rows are appended to OUT.json (rewritten atomically; rows already there are skipped).
"""

import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", "..", "..", ".."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import planner as pb  # noqa: E402
import torch  # noqa: E402

import model.lidar_bev as lb  # noqa: E402
import model.net as mn  # noqa: E402
from curation.metrics import evaluate  # noqa: E402
from curation.oracle import Oracle  # noqa: E402
from curation.pool import load_pool  # noqa: E402
from model.common import set_threads  # noqa: E402
from model.lidar_bev import LidarBEVPlanner  # noqa: E402
from model.reference import _MLP  # noqa: E402

VAR = {"v": "full"}


def forward(self, bev, ego):
    """BEVNet.forward with the plan head's embedding changed by the variant."""
    f1 = self.s1(self.stem(bev))
    f2 = self.s2(f1)
    emb = self.squeeze(f2).flatten(1)
    f = self.fuse(torch.cat([f1, self.up(f2)], dim=1))
    heat = self.heat(f)
    cv = (ego[:, 0] * 10.0)[:, None, None] * self.times[None, None, :]
    base = torch.stack([cv, torch.zeros_like(cv)], dim=-1).expand(-1, 3, -1, -1)
    v, e = VAR["v"], emb
    if v == "none":
        e = torch.zeros_like(emb)
    elif v == "detach":
        e = emb.detach()
    elif v.startswith("drop"):
        e = torch.nn.functional.dropout(emb, float(v[4:]), self.training)
    plan = base + (self.ego_plan(ego) + self.plan(torch.cat([e, ego], dim=1))).view(-1, 3, 6, 2)
    return {"feat": f, "heat": heat, "plan": plan, "embedding": emb}


_train_net = lb.train_net


def train_net(net, cfg, bev, tg, frame_idx, seed, loss_fn, progress=False):
    """lidar-bev's train_net, after fitting the ego branch first for the prior variants."""
    v = VAR["v"]
    if v.startswith("prior"):
        g = torch.Generator().manual_seed(int(seed))
        torch.manual_seed(seed)
        m = _MLP(64)
        opt = torch.optim.AdamW(m.parameters(), lr=3e-3, weight_decay=0.01)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 300)
        x, y, mk, cmd = tg["ego"], tg["ego_fut"], tg["ego_mask"], tg["cmd"]
        n = len(x)
        for _ in range(300):
            perm = torch.randperm(n, generator=g)
            for s in range(0, n, 1024):
                b = perm[s:s + 1024]
                pred = m(x[b])[torch.arange(len(b)), cmd[b]]
                loss = ((pred - y[b]).abs().sum(-1) * mk[b]).sum() / mk[b].sum().clamp(min=1)
                opt.zero_grad()
                loss.backward()
                opt.step()
            sched.step()
        net.ego_plan.load_state_dict(m.net.state_dict())
        if v == "prior-frozen":
            for p in net.ego_plan.parameters():
                p.requires_grad_(False)
    return _train_net(net, cfg, bev, tg, frame_idx, seed, loss_fn, progress)


def main():
    mn.BEVNet.forward = forward
    lb.train_net = train_net
    out, variants = sys.argv[1], sys.argv[2].split(",")
    budgets, seeds = [float(x) for x in sys.argv[3].split(",")], [int(x) for x in sys.argv[4].split(",")]
    splits = sys.argv[5].split(",") if len(sys.argv) > 5 else ["val"]
    set_threads()
    pool = load_pool(None, None)
    train = pool.split("train")
    res = json.load(open(out)) if os.path.exists(out) else []
    for b in budgets:
        for seed in seeds:
            ids = pb.train_ids(train, b, seed)
            for v in variants:
                if any(r["variant"] == v and r["budget"] == b and r["seed"] == seed for r in res):
                    continue
                VAR["v"] = v
                t0 = time.perf_counter()
                fitted = LidarBEVPlanner(epochs=12).fit(train, ids, Oracle(pool), seed)
                row = {"variant": v, "budget": b, "seed": seed, "train_s": round(time.perf_counter() - t0, 1)}
                for sp in splits:
                    s = pool.split(sp)
                    o = fitted.predict(s, s.clip_ids)
                    r = evaluate(s, o, Oracle(pool).labels(s.clip_ids))
                    row[f"{sp}_L2"], row[f"{sp}_col"] = r["L2"]["avg"], r["collision"]["avg"]
                res.append(row)
                with open(out + ".tmp", "w") as f:
                    json.dump(res, f, indent=1)
                os.replace(out + ".tmp", out)
                print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
