import sys

from neuralpuppet.cli import main

sys.exit(main())
