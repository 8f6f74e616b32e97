"""Write tests/fixtures/sam-tiny/: a tiny random SamModel in the Hugging Face layout and golden
outputs of transformers 5.27 for it.

Run with a venv holding torch 2.15 + transformers 5.27 (scripts/setup-torch.sh) and Pillow
(`pip install pillow==11.3.0`, for the PIL image processor):
    python scripts/make-sam-fixture.py [OUT_DIR]

Goldens (f32 unless noted):
- `pixel_values` (2, 3, 64, 64) random; `image_embeddings` = SamModel.get_image_embeddings.
- for each prompt case `points`, `boxes`, `points_boxes` and multimask `mm1` / `mm0`:
  `<case>_pred_masks_<mm>` (low-resolution logits) and `<case>_iou_scores_<mm>`, with the
  prompts as `<case>_input_points` / `_input_labels` / `_input_boxes`.
- automatic mask generation on `amg-image.png` (40 x 48 RGB) as transformers' mask-generation
  pipeline runs it with the PIL `SamImageProcessorPil` (torchvision is not installed, so the one
  torchvision call, `batched_nms`, is replaced by `nms` below, torchvision's greedy algorithm):
  `amg_pixel_values` (the processor's output), `amg_image_embeddings`, `amg_points` (the grid
  in the resized frame), `amg_logits_0` (the first batch's logits upsampled to the image by
  `post_process_masks(binarize=False)`), and after `filter_masks` + NMS: `amg_masks` (u8, K x 40
  x 48), `amg_scores`, `amg_boxes`; `amg_config` = [points_per_side, points_per_batch,
  pred_iou_thresh, stability_score_thresh, stability_score_offset, box_nms_thresh].
"""

import json
import os
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from transformers import SamConfig, SamModel
from transformers.models.sam.image_processing_pil_sam import SamImageProcessorPil, _rle_to_mask

OUT = sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/sam-tiny"
torch.manual_seed(0)
np.random.seed(0)

config = SamConfig(
    vision_config=dict(
        hidden_size=32,
        output_channels=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=64,
        patch_size=8,
        # 8x8 grid in 3x3 windows: the windowed layer pads the grid to 9x9.
        window_size=3,
        global_attn_indexes=[1],
        num_pos_feats=16,
        mlp_dim=64,
    ),
    prompt_encoder_config=dict(hidden_size=32, image_size=64, patch_size=8, mask_input_channels=8),
    mask_decoder_config=dict(
        hidden_size=32, mlp_dim=64, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=32
    ),
)
model = SamModel(config).eval()

# transformers initialises rel_pos and pos_embed to zero and LayerNorms to identity: randomise
# every parameter so that each one matters in the comparison.
with torch.no_grad():
    for name, p in model.named_parameters():
        if "norm" in name and name.endswith("weight"):
            p.copy_(1.0 + 0.1 * torch.randn_like(p))
        elif name.endswith("bias"):
            p.copy_(0.1 * torch.randn_like(p))
        elif "positional_embedding" in name:
            p.copy_(torch.randn_like(p))
        else:
            fan_in = p[0].numel() if p.dim() > 1 else p.numel()
            p.copy_(torch.randn_like(p) / max(fan_in, 1) ** 0.5)
    # Pretrained SAM's mask logits span about ±20; at this init they would span ±0.1, and the
    # stability score (thresholds at ±1) would be 0 for every mask. Scale the hypernetworks'
    # last layers up so that the logits, and with them the filters, behave as a real model's.
    for mlp in model.mask_decoder.output_hypernetworks_mlps:
        mlp.proj_out.weight.mul_(40.0)

os.makedirs(OUT, exist_ok=True)
model.save_pretrained(OUT)
golden = {}

pixel_values = torch.randn(2, 3, 64, 64)
with torch.no_grad():
    emb = model.get_image_embeddings(pixel_values)
golden["pixel_values"] = pixel_values
golden["image_embeddings"] = emb

points = torch.rand(2, 3, 2, 2) * 64
labels = torch.tensor([[[1, 0], [1, -10], [0, 1]], [[1, 1], [-1, 1], [1, -10]]])
x0y0 = torch.rand(2, 3, 2) * 40
boxes = torch.cat([x0y0, x0y0 + 4 + torch.rand(2, 3, 2) * 20], dim=-1)
cases = {
    "points": dict(input_points=points, input_labels=labels),
    "boxes": dict(input_boxes=boxes),
    "points_boxes": dict(
        input_points=points[:, :, :1], input_labels=torch.ones(2, 3, 1, dtype=torch.long), input_boxes=boxes
    ),
}
for case, kw in cases.items():
    for k, v in kw.items():
        golden[f"{case}_{k}"] = v.float()
    for mm in (True, False):
        with torch.no_grad():
            out = model(image_embeddings=emb, multimask_output=mm, **kw)
        tag = "mm1" if mm else "mm0"
        golden[f"{case}_pred_masks_{tag}"] = out.pred_masks
        golden[f"{case}_iou_scores_{tag}"] = out.iou_scores


def nms(boxes, scores, thresh):
    """torchvision.ops.nms: visit boxes by decreasing score, drop those whose IoU with a kept box
    is above `thresh` (areas without +1)."""
    order = torch.argsort(scores, descending=True, stable=True).tolist()
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    keep = []
    for i in order:
        ok = True
        for k in keep:
            iw = (torch.minimum(boxes[i, 2], boxes[k, 2]) - torch.maximum(boxes[i, 0], boxes[k, 0])).clamp(min=0)
            ih = (torch.minimum(boxes[i, 3], boxes[k, 3]) - torch.maximum(boxes[i, 1], boxes[k, 1])).clamp(min=0)
            inter = iw * ih
            if inter / (area[i] + area[k] - inter) > thresh:
                ok = False
                break
        if ok:
            keep.append(i)
    return torch.tensor(keep, dtype=torch.long)


# A small scene: background gradient, three coloured rectangles.
h, w = 40, 48
img = np.zeros((h, w, 3), dtype=np.uint8)
img[..., 0] = np.linspace(40, 90, w, dtype=np.uint8)[None, :]
img[..., 1] = np.linspace(60, 120, h, dtype=np.uint8)[:, None]
img[..., 2] = 80
img[5:20, 6:22] = [220, 40, 40]
img[22:36, 26:44] = [40, 200, 60]
img[8:16, 30:40] = [30, 60, 210]
Image.fromarray(img).save(os.path.join(OUT, "amg-image.png"))

proc = SamImageProcessorPil(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})
inputs = proc(images=img, return_tensors="pt")
pv = inputs["pixel_values"].float()
with torch.no_grad():
    amg_emb = model.get_image_embeddings(pv)
points_per_side, points_per_batch = 8, 16
crop_boxes, grid_points, _, grid_labels = proc.generate_crop_boxes(
    img, target_size=64, crop_n_layers=0, points_per_crop=points_per_side
)
grid_points = grid_points.float()  # (1, n, 1, 2) in the resized frame
n = grid_points.shape[1]
all_logits, all_ious = [], []
for s in range(0, n, points_per_batch):
    with torch.no_grad():
        out = model(
            image_embeddings=amg_emb,
            input_points=grid_points[:, s : s + points_per_batch],
            input_labels=grid_labels[:, s : s + points_per_batch],
            multimask_output=True,
        )
    up = proc.post_process_masks(
        out.pred_masks, inputs["original_sizes"], inputs["reshaped_input_sizes"], binarize=False
    )[0]
    all_logits.append(up)
    all_ious.append(out.iou_scores[0])
ious = torch.cat(all_ious)
# Random weights: thresholds near the middle of what this model produces, so that both filters
# keep some masks and drop others (the real defaults are 0.88 and 0.95).
pred_iou_thresh = float(torch.quantile(ious.flatten(), 0.3))
offset = 1.0
logits = torch.cat(all_logits)
inter = (logits > offset).flatten(2).sum(-1).float()
union = (logits > -offset).flatten(2).sum(-1).float()
stab = inter / union
stability_thresh = float(torch.quantile(stab[ious > pred_iou_thresh], 0.4)) + 1e-4
nms_thresh = 0.7
masks_rle, scores, boxes_k = [], [], []
for up, iou in zip(all_logits, all_ious):
    m, sc, bx = proc.filter_masks(
        up,
        iou,
        (h, w),
        crop_boxes[0],
        pred_iou_thresh=pred_iou_thresh,
        stability_score_thresh=stability_thresh,
        mask_threshold=0.0,
        stability_score_offset=offset,
    )
    masks_rle += m
    scores.append(sc)
    boxes_k.append(bx)
scores = torch.cat(scores)
boxes_k = torch.cat(boxes_k)
keep = nms(boxes_k.float(), scores, nms_thresh)
golden["amg_pixel_values"] = pv
golden["amg_image_embeddings"] = amg_emb
golden["amg_points"] = grid_points[0, :, 0]
golden["amg_logits_0"] = all_logits[0][:4]
golden["amg_filtered_count"] = torch.tensor([len(masks_rle)], dtype=torch.float32)
golden["amg_masks"] = torch.stack([torch.as_tensor(_rle_to_mask(masks_rle[i])) for i in keep.tolist()]).to(torch.uint8)
golden["amg_scores"] = scores[keep]
golden["amg_boxes"] = boxes_k[keep].float()
golden["amg_config"] = torch.tensor(
    [points_per_side, points_per_batch, pred_iou_thresh, stability_thresh, offset, nms_thresh], dtype=torch.float32
)
# The same post-processing with segment-anything's default thresholds on fixed low-resolution
# logits: elliptic blobs of varied steepness (so the stability filter bites), some near-
# duplicates (so NMS bites), random predicted IoUs around the 0.88 threshold.
g = torch.Generator().manual_seed(1)
ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
blobs = []
for i in range(24):
    cx, cy = (torch.rand(2, generator=g) * 24 + 4).tolist()
    rx, ry = (torch.rand(2, generator=g) * 6 + 2).tolist()
    steep = float(torch.rand(1, generator=g) * 70 + 10)
    if i % 2 == 1:  # a near-duplicate of the previous blob
        cx, cy, rx, ry, steep = prev[0] + 0.7, prev[1] - 0.5, prev[2] * 1.1, prev[3], prev[4]
    d2 = ((xs - cx) / rx) ** 2 + ((ys - cy) / ry) ** 2
    blobs.append(steep * (1 - d2) + 0.3 * torch.randn(32, 32, generator=g))
    prev = (cx, cy, rx, ry, steep)
fixed = torch.stack(blobs).reshape(8, 3, 32, 32)
fixed_iou = 0.84 + 0.16 * torch.rand(8, 3, generator=g)
up = proc.post_process_masks([fixed], inputs["original_sizes"], inputs["reshaped_input_sizes"], binarize=False)[0]
m, sc, bx = proc.filter_masks(up, fixed_iou, (h, w), crop_boxes[0])
keep_f = nms(bx.float(), sc, 0.7)
golden["fixed_low_res"] = fixed
golden["fixed_iou"] = fixed_iou
golden["fixed_filtered_count"] = torch.tensor([len(m)], dtype=torch.float32)
golden["fixed_masks"] = torch.stack([torch.as_tensor(_rle_to_mask(m[i])) for i in keep_f.tolist()]).to(torch.uint8)
golden["fixed_scores"] = sc[keep_f]
golden["fixed_boxes"] = bx[keep_f].float()
print(f"fixed logits: {len(m)} of 24 pass the default filters, {len(keep_f)} after NMS")

golden = {k: v.detach().clone().contiguous() for k, v in golden.items()}
save_file(golden, os.path.join(OUT, "golden.safetensors"))
print(
    f"wrote {OUT}: {len(golden)} goldens; amg kept {len(keep)} of {len(masks_rle)} filtered masks "
    f"(of {ious.numel()}); thresholds iou {pred_iou_thresh:.4f} stability {stability_thresh:.4f}"
)
with open(os.path.join(OUT, "config.json")) as f:
    cfg = json.load(f)
print("model_type", cfg.get("model_type"), "keys", sorted(cfg)[:6])
