"""PyTorch reference for `storm bench backbone`: a DINOv2 forward at 224² in transformers'
own `Dinov2Model` (random weights, the hub config of the named size: position embeddings for 518²
interpolated to the 16 × 16 grid on every call, as storm does), up to the last block's output.
usage: torch_backbone.py [--models small,base] [--batch 1,8] [--size 224] [--iters 5] [--threads 2]
                         [--autocast none|bf16]
--autocast bf16: the forward under torch.autocast("cpu", bfloat16) (oneDNN's AMX/AVX-512-BF16 path).
Prints one JSON line per (model, batch) with the best and the median ms per batch.
"""
import argparse, json, statistics, time

import torch
from transformers import Dinov2Config, Dinov2Model

SIZES = {"small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16)}

p = argparse.ArgumentParser()
p.add_argument("--models", default="small,base")
p.add_argument("--batch", default="1,8")
p.add_argument("--size", type=int, default=224)
p.add_argument("--iters", type=int, default=5)
p.add_argument("--threads", type=int, default=2)
p.add_argument("--autocast", choices=["none", "bf16"], default="none")
a = p.parse_args()
torch.set_num_threads(a.threads)
torch.manual_seed(0)

for name in a.models.split(","):
    d, layers, heads = SIZES[name]
    cfg = Dinov2Config(hidden_size=d, num_hidden_layers=layers, num_attention_heads=heads,
                       intermediate_size=4 * d, image_size=518, patch_size=14, hidden_act="gelu",
                       layer_norm_eps=1e-6, attn_implementation="sdpa")
    model = Dinov2Model(cfg).eval()
    for b in (int(x) for x in a.batch.split(",")):
        x = torch.randn(b, 3, a.size, a.size)

        def run():
            with torch.inference_mode(), torch.autocast(
                    "cpu", dtype=torch.bfloat16, enabled=a.autocast == "bf16"):
                # STORM's target: the last block's tokens before the final LayerNorm.
                return model(pixel_values=x, output_hidden_states=True).hidden_states[-1]

        run()  # warm-up
        ts = []
        for _ in range(a.iters):
            t = time.perf_counter()
            run()
            ts.append(time.perf_counter() - t)
        print(json.dumps({"impl": "pytorch " + torch.__version__, "bench": "backbone",
                          "model": "dinov2-" + name, "size": a.size, "batch": b,
                          "autocast": a.autocast, "threads": a.threads,
                          "ms_per_batch_best": min(ts) * 1e3,
                          "ms_per_batch_median": statistics.median(ts) * 1e3,
                          "images_per_s": b / statistics.median(ts)}), flush=True)
