"""Connect Four, in one place: the batched TorchRL env against ESPER's opponent (:mod:`.env`), the
bitboard solver (:mod:`.solver`, numba) and the data-collection policies (:mod:`.policies`).
docs/connect_four.md has the rules, the opponent and the dataset. It is the ``[connect-four]`` extra
(``pip install "torchrl_lpt[connect-four]"``: numba); without it, importing it raises an ``ImportError``
naming the extra.

The env's names are importable from here (``from torchrl_lpt.envs.connect_four import ConnectFourEnv``).
"""
from .env import (DEVIATION_COLUMN, DEVIATION_PROB, N_ACTIONS, OBS_DIM, OBS_SHAPE, ConnectFourEnv,
                  ConnectFourGame, ESPEROpponent, decode_observation, default_solver, drop, encode_observation,
                  legal_columns, remap_illegal, stone_count)

__all__ = ["ConnectFourEnv", "ConnectFourGame", "ESPEROpponent", "default_solver", "encode_observation",
           "decode_observation", "legal_columns", "remap_illegal", "drop", "stone_count", "N_ACTIONS", "OBS_DIM",
           "OBS_SHAPE", "DEVIATION_PROB", "DEVIATION_COLUMN"]
