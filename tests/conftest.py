"""Suite-wide settings.

One torch thread: the tests run many small tensor ops, where a second thread costs more in
hand-off than it gains (10-20x slower on a loaded 2-core machine), and CI has two cores.
"""

import torch

torch.set_num_threads(1)
