"""``python -m futuredd_agent``: every field where one preset departs from another, as docs/agent.md's markdown
table (by default how ``cpu`` departs from the paper's)."""

import argparse

from futuredd_agent.config import PRESETS, preset_differences_table

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m futuredd_agent", description=__doc__.replace("``", ""))
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--reference", default="paper", choices=sorted(PRESETS))
    args = parser.parse_args()
    print(preset_differences_table(args.preset, args.reference))
