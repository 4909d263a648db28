"""`python -m isosr_addon.training dataset|train|export|evaluate ...`, and `... ao dataset|train|export` (aonet.py)."""
import importlib
import sys

COMMANDS = {"dataset": "dataset", "train": "train", "export": "export", "evaluate": "evaluate", "ao": "aonet"}

if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        print(f"usage: python -m isosr_addon.training {{{'|'.join(COMMANDS)}}} [options]", file=sys.stderr)
        sys.exit(2)
    module = importlib.import_module(f"isosr_addon.training.{COMMANDS[sys.argv[1]]}")
    sys.exit(module.main(sys.argv[2:]))
