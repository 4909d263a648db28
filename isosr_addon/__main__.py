import sys

from .cancel import sigint_deferred

try:
    with sigint_deferred():   # numpy and numba load here (see cancel.py)
        from .cli import main
except KeyboardInterrupt:
    print("\nisosr: cancelled", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
