"""osil: One-Shot Imitation Learning (Duan et al., 2017), reproduced."""

import time as _time

__version__ = "0.1.0"

# When this process imported osil: osil.provenance refuses to compute a code version from a
# source file modified after it (the process runs the code it imported, the file says otherwise).
IMPORTED_AT = _time.time()
