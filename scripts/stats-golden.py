"""Write tests/fixtures/stats-golden.json: McNemar's exact p-values computed by scipy, for
tests/statistics.rs (which reads the JSON, so the tests need no scipy).

    python scripts/stats-golden.py        # with scipy installed (any recent version)

For each (b, c) of discordant pairs: scipy.stats.binomtest(min(b, c), b + c, 0.5).pvalue,
which is McNemar's exact test as statsmodels' mcnemar(table, exact=True) computes it. scipy
refuses n = 0; for b = c = 0 the file holds statsmodels' formula min(1, 2 * binom.cdf(0, 0, 0.5)).
"""

import json
import pathlib

import scipy
from scipy.stats import binom, binomtest

CASES = [
    (0, 0), (0, 1), (1, 0), (0, 5), (5, 0), (1, 9), (2, 3), (3, 3), (4, 4), (7, 20),
    (12, 13), (15, 30), (50, 50), (0, 60), (100, 130), (400, 480), (1000, 1100),
    (2500, 2600), (3, 40), (25, 5), (10, 200), (300, 600),
]

out = []
for b, c in CASES:
    n, k = b + c, min(b, c)
    if n == 0:
        p = min(1.0, 2.0 * float(binom.cdf(0, 0, 0.5)))
        how = "statsmodels: min(1, 2 * binom.cdf(0, 0, 0.5))"
    else:
        p = float(binomtest(k, n, 0.5).pvalue)
        how = "scipy.stats.binomtest(min(b, c), b + c, 0.5).pvalue"
    out.append({"b": b, "c": c, "p_value": p, "how": how})

path = pathlib.Path(__file__).resolve().parent.parent / "tests/fixtures/stats-golden.json"
doc = {"scipy": scipy.__version__, "mcnemar_exact": out}
path.write_text(json.dumps(doc, indent=1) + "\n")
print(f"wrote {path} ({len(out)} cases, scipy {scipy.__version__})")
