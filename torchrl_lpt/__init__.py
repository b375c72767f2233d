"""torchrl_lpt: the Latent Plan Transformer (Kong et al., NeurIPS 2024) as a TorchRL plugin."""
from ._notices import silence_adroit_notice

silence_adroit_notice()  # before anything imports gymnasium_robotics (see _notices)

from .actor import LPTActor  # noqa: E402
from .chains import write_back_chains  # noqa: E402
from .factory import make_lpt_modules  # noqa: E402
from .langevin import OFFICIAL_LANGEVIN_STEP, infer_plan, langevin_sample, plan_log_prob  # noqa: E402
from .objectives import LPTLoss  # noqa: E402

__version__ = "0.1.0"
__all__ = ["LPTLoss", "LPTActor", "make_lpt_modules", "langevin_sample", "plan_log_prob", "infer_plan",
           "write_back_chains", "OFFICIAL_LANGEVIN_STEP"]
