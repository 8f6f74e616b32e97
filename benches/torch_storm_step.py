# Copied unchanged (below this header) from the STORM project's shared benchmark folder
# (shared/bench/torch_storm_step.py, written for this project as the PyTorch side of
# `storm bench pretrain-step`; docs/performance.md). Needs torch: pip install torch.
"""PyTorch reference of one STORM stage-1 training step on cached frozen features, for side-by-side
speed comparison with the Rust implementation. Architecture per DINOSAUR/OCLF + STORM losses.
usage: torch_storm_step.py [--batch B] [--patches N] [--feat D] [--clip-dim E] [--slots K] [--steps S] [--threads T] [--autocast bf16]
--autocast bf16: the forward under torch.autocast("cpu", bfloat16) (AMX on CPUs that have it), f32 weights and AdamW
prints JSON: {"steps_per_s": ..., "ms_per_step": ...}
"""
import argparse, json, math, time
import torch, torch.nn as nn, torch.nn.functional as F

p = argparse.ArgumentParser()
p.add_argument("--batch", type=int, default=16); p.add_argument("--patches", type=int, default=256)
p.add_argument("--feat", type=int, default=768); p.add_argument("--clip-dim", type=int, default=512)
p.add_argument("--text-dim", type=int, default=512); p.add_argument("--slots", type=int, default=7)
p.add_argument("--slot-dim", type=int, default=256); p.add_argument("--dec-hidden", type=int, default=2048)
p.add_argument("--steps", type=int, default=10); p.add_argument("--threads", type=int, default=2)
p.add_argument("--autocast", choices=["none", "bf16"], default="none")
a = p.parse_args()
torch.set_num_threads(a.threads); torch.manual_seed(0)

def mlp(i, h, o, ln=True):
    return nn.Sequential(*( [nn.LayerNorm(i)] if ln else []), nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))

class SlotAttention(nn.Module):
    def __init__(s, dim, iters=3, eps=1e-8):
        super().__init__(); s.iters, s.eps, s.scale = iters, eps, dim ** -0.5
        s.norm_in, s.norm_slots = nn.LayerNorm(dim), nn.LayerNorm(dim)
        s.q, s.k, s.v = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        s.gru = nn.GRUCell(dim, dim); s.ff = mlp(dim, 4 * dim, dim)
    def forward(s, x, slots):
        x = s.norm_in(x); k, v = s.k(x), s.v(x)
        for _ in range(s.iters):
            prev = slots
            q = s.q(s.norm_slots(slots))
            attn = torch.einsum("bkd,bnd->bkn", q, k).mul(s.scale).softmax(1)
            masks = attn
            w = (attn + s.eps); w = w / w.sum(-1, keepdim=True)
            upd = torch.einsum("bkn,bnd->bkd", w, v)
            slots = s.gru(upd.reshape(-1, upd.shape[-1]), prev.reshape(-1, prev.shape[-1])).view_as(prev)
            slots = slots + s.ff(slots)
        return slots, masks

class Storm(nn.Module):
    def __init__(s):
        super().__init__()
        s.inp = mlp(a.feat, a.feat, a.slot_dim)
        s.cond = nn.Linear(a.text_dim, a.slot_dim); s.free = nn.Parameter(torch.randn(1, a.slots, a.slot_dim) * 0.01)
        s.sa = SlotAttention(a.slot_dim)
        s.pos = nn.Parameter(torch.randn(1, 1, a.patches, a.slot_dim) * 0.02)
        s.dec = nn.Sequential(nn.Linear(a.slot_dim, a.dec_hidden), nn.ReLU(), nn.Linear(a.dec_hidden, a.dec_hidden), nn.ReLU(),
                              nn.Linear(a.dec_hidden, a.dec_hidden), nn.ReLU(), nn.Linear(a.dec_hidden, a.feat + 1))
    def forward(s, feats, clip_feats, text, cond_mask):
        init = torch.where(cond_mask[..., None], s.cond(text), s.free.expand(feats.shape[0], -1, -1))
        slots, masks = s.sa(s.inp(feats), init)
        out = s.dec(slots[:, :, None, :] + s.pos)
        rec_k, alpha = out[..., :-1], out[..., -1:].softmax(1)
        rec = (rec_k * alpha).sum(1)
        l_rec = F.mse_loss(rec, feats)
        pooled = F.normalize(torch.einsum("bkn,bne->bke", masks, clip_feats), dim=-1)
        z = F.normalize(text, dim=-1)
        logits = torch.einsum("bme,bke->bmk", z, pooled) / 0.1
        tgt = torch.arange(a.slots).expand(feats.shape[0], -1)
        l_sem = F.cross_entropy(logits[cond_mask], tgt[cond_mask])
        use = masks.sum(-1); P = use / (use.sum(-1, keepdim=True) + 1e-8)
        H = -(P * (P + 1e-8).log()).sum(-1) / math.log(a.slots)
        l_pen = 1 - H.mean()
        return l_rec + 0.1 * (l_sem + l_pen)

m = Storm(); opt = torch.optim.AdamW(m.parameters(), lr=4e-4)
B = a.batch
feats = torch.randn(B, a.patches, a.feat); clipf = torch.randn(B, a.patches, a.clip_dim)
text = torch.randn(B, a.slots, a.text_dim); cm = torch.zeros(B, a.slots, dtype=torch.bool); cm[:, :4] = True
def step():
    opt.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.autocast == "bf16"):
        loss = m(feats, clipf, text, cm)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0); opt.step(); return loss.item()
for _ in range(2): step()
t = time.perf_counter()
for _ in range(a.steps): step()
dt = (time.perf_counter() - t) / a.steps
print(json.dumps({"impl": "pytorch " + torch.__version__, "threads": a.threads, "autocast": a.autocast, "batch": B, "ms_per_step": dt * 1e3, "steps_per_s": 1 / dt,
                  "params": sum(p.numel() for p in m.parameters())}))
