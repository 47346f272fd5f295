"""`python -m benchmarks.gpu [--smoke] [--out DIR] [--budget-s S] [--sections 1,2,...]`:
the package docstring (benchmarks/gpu/__init__.py) says what runs."""

import sys

from benchmarks.gpu.harness import main

if __name__ == "__main__":
    sys.exit(main())
