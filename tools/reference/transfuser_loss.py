#!/usr/bin/env python3
"""TransFuser's loss (NAVSIM's transfuser_loss.py) in numpy, with scipy's linear_sum_assignment.

An independent evaluation for the tests: it reads predictions and targets with NAVSIM's names from two
safetensors files and prints the unweighted terms and the weighted total as JSON. It follows the official
code step by step (float32 matching costs, cost matrix [prediction, ground truth], the ground truth gathered
by the assignment's column indices, the box L1 divided by the batch's valid boxes, at least one).

    python transfuser_loss.py PRED.safetensors TARGETS.safetensors
"""

import json
import sys

import numpy as np
from safetensors.numpy import load_file
from scipy.optimize import linear_sum_assignment

W_TRAJ, W_CLASS, W_BOX, W_BEV = 10.0, 10.0, 1.0, 10.0


def bce_with_logits(x, y):
    max_val = np.maximum(-x, 0)
    return (1 - y) * x + max_val + np.log(np.exp(-max_val) + np.exp(-x - max_val))


def main(pred_path, target_path):
    p = load_file(pred_path)
    t = load_file(target_path)
    traj = np.abs(p["trajectory"].astype(np.float64) - t["trajectory"].astype(np.float64)).mean()

    gt_states = t["agent_states"].astype(np.float32)
    gt_valid = t["agent_labels"].astype(np.float32)
    pred_states = p["agent_states"].astype(np.float32)
    pred_logits = p["agent_labels"].astype(np.float32)
    b, n = pred_states.shape[:2]
    num_gt = gt_valid.sum()
    num_gt = num_gt if num_gt > 0 else num_gt + 1

    # _get_ce_cost and _get_l1_cost, in float32, permuted to [b, pred, gt].
    ce_cost = bce_with_logits(pred_logits[:, None, :], gt_valid[:, :, None]).transpose(0, 2, 1)
    l1_cost = (gt_valid[..., None] * np.abs(gt_states[:, :, None, :2] - pred_states[:, None, :, :2]).sum(-1)).transpose(0, 2, 1)
    cost = np.float32(W_CLASS) * ce_cost + np.float32(W_BOX) * l1_cost

    ce_sum, l1_sum = 0.0, 0.0
    for i in range(b):
        rows, cols = linear_sum_assignment(cost[i].astype(np.float64))
        ps, pl = pred_states[i][rows].astype(np.float64), pred_logits[i][rows].astype(np.float64)
        gs, gv = gt_states[i][cols].astype(np.float64), gt_valid[i][cols].astype(np.float64)
        l1_sum += (np.abs(ps - gs).sum(-1) * gv).sum()
        ce_sum += bce_with_logits(pl, gv).sum()
    agent_box = l1_sum / float(num_gt)
    agent_class = ce_sum / (b * n)

    logits = p["bev_semantic_map"].astype(np.float64)  # [B, C, H, W]
    classes = t["bev_semantic_map"].astype(np.int64)  # [B, H, W]
    m = logits.max(axis=1, keepdims=True)
    lse = (m + np.log(np.exp(logits - m).sum(axis=1, keepdims=True)))[:, 0]
    picked = np.take_along_axis(logits, classes[:, None], axis=1)[:, 0]
    bev = (lse - picked).mean()

    total = W_TRAJ * traj + W_CLASS * agent_class + W_BOX * agent_box + W_BEV * bev
    print(json.dumps({"trajectory": traj, "agent_class": agent_class, "agent_box": agent_box,
                      "bev_semantic": bev, "total": total}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
