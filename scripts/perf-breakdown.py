#!/usr/bin/env python3
"""Share of CPU time per op class from a `perf record` profile of a storm command.

    perf record -F 999 -o /tmp/p.data -- target/release/storm --threads 2 bench pretrain-step ...
    perf report -i /tmp/p.data --stdio --no-children --sort symbol 2>/dev/null | scripts/perf-breakdown.py

Classes by symbol name (release builds keep function names): candle's gemm, storm's fused
kernels (src/nn/fused.rs, one class each), candle's elementwise unary maps (exp, erf, ...),
binary and broadcast maps, reductions, strided copies (`contiguous()`, narrow/cat), allocation
and zeroing (malloc, page clearing), thread-pool barrier and scheduling, and the rest. Prints a
Markdown table, largest first.
"""
import re
import sys

CLASSES = [
    ("fused softmax fwd/bwd", r"storm::nn::fused::.*[Ss]oftmax|softmax_block"),
    ("fused LayerNorm fwd/bwd", r"storm::nn::fused::.*(LayerNorm|row_stats)"),
    ("fused GELU fwd/bwd", r"storm::nn::fused::.*(Gelu|map_elementwise)"),
    ("fused bias add / column sums", r"storm::nn::fused::.*(AddBias|ColumnSums|column_sums)"),
    ("fused slot+pos add+ReLU fwd/bwd", r"storm::nn::fused::.*BroadcastAddRelu"),
    ("gemm", r"gemm|matmul|MatMul|sgemm|microkernel|pack_(lhs|rhs)"),
    # candle's pool workers spin in a loop inlined into the thread's entry point.
    ("barrier / threading", r"Barrier|barrier|spin_loop|rayon|crossbeam|sched_yield|futex|__sched|"
                            r"pthread|do_syscall|entry_SYSCALL|schedule|finish_task_switch|park|"
                            r"__rust_begin_short_backtrace|LocalKey|call_trampoline"),
    ("candle softmax / layer norm kernels", r"candle_nn::ops::.*(oftmax|LayerNorm|layer_norm)"),
    ("elementwise unary (exp, erf, relu, ...)", r"unary_map|UnaryOp|erff?|expf?$|tanhf?|libm|Gelu|Exp|Relu|Sqr|Sqrt|Affine|affine|powf"),
    ("binary / broadcast ops", r"binary_map|BinaryOp|broadcast|Mul|Add|Sub|Div|Maximum|Minimum|cmp|where_cond|WCond"),
    # candle's generic strided map: reductions (sum/max over a dim), affine, to_dtype, index ops.
    ("reductions and strided maps (candle Map1)", r"[Rr]educe|ReduceSum|ReduceIndex|sum_impl|fast_sum|fast_max|Map1::map|Map2::map"),
    ("copies (contiguous, narrow, cat)", r"copy_strided|copy2d|copy_from|memcpy|memmove|Copy|copy_"),
    ("allocation / zeroing", r"malloc|free|cfree|alloc|clear_page|memset|zeros|page_fault|_raw_spin|mmap|munmap|asm_exc|handle_mm|do_anonymous|rmqueue|get_page|zap_|release_pages|__memset"),
]

rows = {}
total = 0.0
for line in sys.stdin:
    m = re.match(r"\s*([0-9.]+)%\s+(.*)$", line)
    if not m:
        continue
    pct, sym = float(m.group(1)), m.group(2).strip()
    sym = re.sub(r"^\[[.k]\]\s*", "", sym)
    total += pct
    for name, pat in CLASSES:
        if re.search(pat, sym):
            rows[name] = rows.get(name, 0.0) + pct
            break
    else:
        rows["other"] = rows.get("other", 0.0) + pct

print("| op class | share of samples |")
print("|---|---|")
for name, pct in sorted(rows.items(), key=lambda kv: -kv[1]):
    print(f"| {name} | {100 * pct / total:.1f} % |")
