"""Training: models, the data pipeline, supervised pretraining and the online DQN finetune.

Importing this package before torch makes OpenMP's idle threads sleep instead of spin
(``OMP_WAIT_POLICY=PASSIVE``, unless already set): with the finetune's env workers on the same two
cores, spinning learner threads took their CPU (collector 0.68x -> 0.90x of bare render fps).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
