"""The pilot's task choice (issue #29): 4 tasks whose image-BC success lies in [0.2, 0.8], nearest 0.5 first.

    python experiments/data_efficiency/choose.py EVAL_JSON OUT_JSON
"""

import json
import sys

LOW, HIGH, COUNT = 0.2, 0.8, 4


def choose(rates: dict[str, float]) -> dict:
    inside = sorted((t for t, r in rates.items() if LOW <= r <= HIGH), key=lambda t: (abs(rates[t] - 0.5), t))
    outside = sorted((t for t in rates if t not in inside), key=lambda t: (min(abs(rates[t] - LOW), abs(rates[t] - HIGH)), t))
    chosen = (inside + outside)[:COUNT]
    return {"rule": f"BC success in [{LOW}, {HIGH}], nearest 0.5 first; the nearest outside fill up", "rates": rates,
            "inside_band": inside, "chosen": chosen, "filled_from_outside": [t for t in chosen if t not in inside]}


if __name__ == "__main__":
    ev = json.load(open(sys.argv[1]))
    rates = {t: float(v["success_rate"]) for t, v in ev["tasks"].items()}
    out = choose(rates)
    json.dump(out, open(sys.argv[2], "w"), indent=2)
    print(json.dumps(out, indent=2))
