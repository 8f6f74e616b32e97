"""PyTorch reference for `storm bench closed-loop`: one 224² frame → one action chunk at batch 1.
DINOv2 ViT-S/14 or ViT-B/14 (transformers' `Dinov2Model`, random weights, last block without the final
norm), the STORM module's encoder at the paper's size (input MLP LN·F→F→256, CTRL-O conditioned init,
DINOSAUR slot attention: K 7, 3 iterations, GRU, residual MLP), the patch-centre mask encoding and the
policy of configs/policy-cpu.toml (pre-LN causal transformer, d 128, 4 heads, ff 256, 2 layers, 4-frame
history of 1 proprio + 7 slot tokens, task and [ACT] tokens, MSE head to a 10 × 4 chunk); the other 3
history frames' tokens are reused, as a running controller (and the storm benchmark) does.
usage: torch_closed_loop.py [--models small,base] [--iters 5] [--threads 2] [--autocast none|bf16]
Prints one JSON line per model with the mean ms of the three parts and the total.
"""
import argparse, json, time

import torch, torch.nn as nn, torch.nn.functional as F
from transformers import Dinov2Config, Dinov2Model

SIZES = {"small": (384, 12, 6), "base": (768, 12, 12)}
K, SLOT, TEXT, HIST, CHUNK, ACT = 7, 256, 512, 4, 10, 4

p = argparse.ArgumentParser()
p.add_argument("--models", default="small,base")
p.add_argument("--size", type=int, default=224)
p.add_argument("--iters", type=int, default=5)
p.add_argument("--threads", type=int, default=2)
p.add_argument("--autocast", choices=["none", "bf16"], default="none")
a = p.parse_args()
torch.set_num_threads(a.threads)
torch.manual_seed(0)


def mlp(i, h, o, ln=True):
    return nn.Sequential(*([nn.LayerNorm(i)] if ln else []), nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


class SlotAttention(nn.Module):  # as benches/torch_storm_step.py
    def __init__(s, dim, iters=3, eps=1e-8):
        super().__init__(); s.iters, s.eps, s.scale = iters, eps, dim ** -0.5
        s.norm_in, s.norm_slots = nn.LayerNorm(dim), nn.LayerNorm(dim)
        s.q, s.k, s.v = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        s.gru = nn.GRUCell(dim, dim); s.ff = mlp(dim, 4 * dim, dim)

    def forward(s, x, slots):
        x = s.norm_in(x); k, v = s.k(x), s.v(x)
        for _ in range(s.iters):
            prev = slots
            attn = torch.einsum("bkd,bnd->bkn", s.q(s.norm_slots(slots)), k).mul(s.scale).softmax(1)
            masks = attn
            w = attn + s.eps; w = w / w.sum(-1, keepdim=True)
            upd = torch.einsum("bkn,bnd->bkd", w, v)
            slots = s.gru(upd.reshape(-1, SLOT), prev.reshape(-1, SLOT)).view_as(prev)
            slots = slots + s.ff(slots)
        return slots, masks


class Encoder(nn.Module):
    def __init__(s, feat):
        super().__init__()
        s.inp = mlp(feat, feat, SLOT); s.cond = nn.Linear(TEXT, SLOT)
        s.free = nn.Parameter(torch.randn(1, K, SLOT) * 0.01); s.sa = SlotAttention(SLOT)

    def forward(s, feats, text, cond_mask):
        init = torch.where(cond_mask[..., None], s.cond(text), s.free.expand(feats.shape[0], -1, -1))
        return s.sa(s.inp(feats), init)


class Policy(nn.Module):
    def __init__(s, vis_dim, d=128, heads=4, ff=256, layers=2):
        super().__init__()
        s.vis, s.prop, s.task = nn.Linear(vis_dim, d), nn.Linear(4, d), nn.Linear(TEXT, d)
        s.time = nn.Parameter(torch.zeros(HIST, d)); s.index = nn.Parameter(torch.zeros(K, d))
        s.ty = nn.Parameter(torch.zeros(4, d)); s.act = nn.Parameter(torch.zeros(1, d))
        layer = nn.TransformerEncoderLayer(d, heads, ff, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        s.tf = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        s.norm, s.head = nn.LayerNorm(d), nn.Linear(d, CHUNK * ACT)

    def forward(s, visual, proprio, task):
        b = visual.shape[0]
        prop = (s.prop(proprio) + s.time + s.ty[0]).unsqueeze(2)
        vt = s.vis(visual) + s.time[:, None] + s.index + s.ty[1]
        frames = torch.cat([prop, vt], 2).reshape(b, -1, prop.shape[-1])
        h = torch.cat([frames, (s.task(task) + s.ty[2])[:, None], (s.act + s.ty[3]).expand(b, 1, -1)], 1)
        n = h.shape[1]
        mask = torch.triu(torch.full((n, n), float("-inf")), 1)
        h = s.tf(h, mask=mask, is_causal=True)
        return s.head(s.norm(h[:, -1])).view(b, CHUNK, ACT)


for name in a.models.split(","):
    d, layers, heads = SIZES[name]
    cfg = Dinov2Config(hidden_size=d, num_hidden_layers=layers, num_attention_heads=heads,
                       intermediate_size=4 * d, image_size=518, patch_size=14, hidden_act="gelu",
                       layer_norm_eps=1e-6, attn_implementation="sdpa")
    dino = Dinov2Model(cfg).eval()
    enc, pol = Encoder(d).eval(), Policy(SLOT + 2).eval()
    gh = a.size // 14
    ys, xs = torch.meshgrid(((torch.arange(gh) + 0.5) / gh) * 2 - 1, ((torch.arange(gh) + 0.5) / gh) * 2 - 1,
                            indexing="ij")
    coords = torch.stack([xs.flatten(), ys.flatten()], -1)  # (N, 2)
    x = torch.randn(1, 3, a.size, a.size)
    text = torch.randn(1, K, TEXT); cm = torch.zeros(1, K, dtype=torch.bool); cm[:, :2] = True
    hist = torch.randn(1, HIST - 1, K, SLOT + 2)
    proprio, task = torch.zeros(1, HIST, 4), torch.zeros(1, TEXT)

    def one():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.autocast == "bf16"):
            t0 = time.perf_counter()
            f = dino(pixel_values=x, output_hidden_states=True).hidden_states[-1][:, 1:]
            t1 = time.perf_counter()
            slots, masks = enc(f, text, cm)
            centre = masks.float() @ coords / (masks.float().sum(-1, keepdim=True) + 1e-8)
            tok = torch.cat([slots.float(), centre], -1)
            t2 = time.perf_counter()
            chunk = pol(torch.cat([hist, tok[:, None]], 1), proprio, task).float().numpy()
            t3 = time.perf_counter()
        return t1 - t0, t2 - t1, t3 - t2

    one()
    s = [0.0, 0.0, 0.0]
    for _ in range(a.iters):
        s = [u + v for u, v in zip(s, one())]
    bb, sl, po = (v / a.iters * 1e3 for v in s)
    print(json.dumps({"impl": "pytorch " + torch.__version__, "bench": "closed-loop", "model": "dinov2-" + name,
                      "size": a.size, "autocast": a.autocast, "threads": a.threads, "backbone_ms": bb,
                      "slots_ms": sl, "policy_ms": po, "total_ms": bb + sl + po}), flush=True)
