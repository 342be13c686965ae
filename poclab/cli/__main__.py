import sys

from poclab.cli import main

sys.exit(main())
