import sys

from glissando.cli import main

sys.exit(main())
