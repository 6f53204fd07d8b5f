import sys

from fmnet.cli import main

sys.exit(main())
