"""Moved: the decoder's loss is `vidihand.decoder.losses`. This old name stays an alias of that very
module (not a copy) while vidihand/data and some tests still import it from here."""

import sys

from vidihand.decoder import losses

sys.modules[__name__] = losses
