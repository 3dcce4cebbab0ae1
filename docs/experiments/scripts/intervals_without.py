"""Bootstrap intervals of an evaluation with some strategies left out, so that the agent's
"x best baseline" is the ratio to the best of the rest (for example without the one-box rule,
which is not one of the issue's non-learned strategies).

usage: python docs/experiments/scripts/intervals_without.py RESULTS_JSON NAME[,NAME...] > OUT.md
"""

import json
import sys
from pathlib import Path

from agent.intervals import bootstrap, format_intervals

results = json.loads(Path(sys.argv[1]).read_text())
drop = sys.argv[2].split(",")
results["strategies"] = {k: v for k, v in results["strategies"].items() if k not in drop}
left_out = ", ".join(drop)
print(f"Intervals with {left_out} left out: the agent's best baseline is the best of the rest.\n")
print(format_intervals({"all": bootstrap(results)["all"]}), end="")
