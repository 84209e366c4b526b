"""The local corrective's masks (training setting ``corrective_input: "local"``, an experiment; see
docs/reference.md, the corrective variant): which vertex group every unit of every layer belongs to, and
the 0/1 masks that keep each group's units reading only its own joints' features and units (numpy only).
"""
from __future__ import annotations

import numpy as np


def allocate(n: int, weights) -> list:
    """``n`` units shared out by ``weights`` (at least one each, largest remainders): (n,) each unit's group."""
    w = np.asarray(weights, dtype=np.float64)
    if len(w) > n:
        raise ValueError(f"{len(w)} groups cannot share {n} units")
    count = np.maximum(1, np.floor(w / w.sum() * (n - len(w))).astype(int) + 1)
    while count.sum() < n:
        count[np.argmax(w / count)] += 1
    while count.sum() > n:
        count[np.argmax(np.where(count > 1, count, 0))] -= 1
    return [int(g) for g, c in enumerate(count) for _ in range(c)]


def group_read(local: dict) -> np.ndarray:
    """(G, 3J) 1 where a group reads a joint's position coordinate."""
    J = int(local["joints"])
    M = np.zeros((len(local["reads"]), 3 * J))
    for g, joints in enumerate(local["reads"]):
        for j in joints:
            M[g, 3 * j:3 * j + 3] = 1.0
    return M


def local_masks(config: dict) -> dict:
    """{parameter name: (out, in) 0/1 mask} of a local corrective (config ``local``): every layer's units
    belong to a vertex group (``enc_group``, ``latent_group``, ``dec_group``, ``comp_group``: the PCA
    components of that group's vertices); the first layers read only the features (positions, then each
    velocity lag) of the group's joints, and every later weight joins units of one group."""
    loc = config["local"]
    J, blocks = int(loc["joints"]), int(loc["blocks"])
    feat_read = np.zeros((len(loc["reads"]), blocks * 3 * J), bool)
    for g, joints in enumerate(loc["reads"]):
        m = np.zeros((blocks, J, 3), bool)
        m[:, joints] = True
        feat_read[g] = m.ravel()

    def within(rows, cols):
        return (np.asarray(rows)[:, None] == np.asarray(cols)[None, :]).astype(np.float32)
    enc, dec, lat, comp = loc["enc_group"], loc["dec_group"], loc["latent_group"], loc["comp_group"]
    masks = {"enc.0.weight": feat_read[enc[0]].astype(np.float32)}
    for i in range(1, len(enc)):
        masks[f"enc.{i}.weight"] = within(enc[i], enc[i - 1])
    masks["head.weight"] = within(list(lat) * 2, enc[-1])
    if config.get("enc_skip"):
        masks["enc_skip.weight"] = feat_read[lat].astype(np.float32)
    masks["dec.0.weight"] = within(dec[0], lat)
    for i in range(1, len(dec)):
        masks[f"dec.{i}.weight"] = within(dec[i], dec[i - 1])
    masks["out.weight"] = within(comp, dec[-1])
    if config.get("skip"):
        masks["skip.weight"] = within(comp, lat)
    return masks
