"""Map-free trajectory prediction (docs/design.md §12.6): an interaction module over the agents' query histories
and a multi-modal trajectory decoder (K = 6 modes x 12 steps of 0.5 s, with mode logits)."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["MapFreeInteraction", "TrajectoryDecoder"]


class MapFreeInteraction(nn.Module):
    """The paper's variant without an HD map: each agent's history of query embeddings is encoded
    by self-attention into one vector (the current step's token), then the agents attend to each
    other (global self-attention across agents).

    Forward: current (A, E) the agents' embeddings now; history (A, M, E) past embeddings, oldest
    first; history_valid (A, M) bool; agent_valid: optional (A,) bool, the agents the others may
    attend to (None: all; the empty slots of a fixed track capacity are not). Returns (A, E).
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, ffn_dims: int = 512, dropout: float = 0.1,
                 max_history: int = 4) -> None:
        super().__init__()
        self.time_embedding = nn.Parameter(torch.zeros(max_history + 1, embed_dims))
        nn.init.normal_(self.time_embedding, std=0.02)
        self.history_encoder = nn.TransformerEncoderLayer(embed_dims, num_heads, ffn_dims, dropout, batch_first=True)
        self.agent_interaction = nn.TransformerEncoderLayer(embed_dims, num_heads, ffn_dims, dropout, batch_first=True)

    def forward(self, current: torch.Tensor, history: torch.Tensor, history_valid: torch.Tensor,
                agent_valid: torch.Tensor | None = None) -> torch.Tensor:
        if current.shape[0] == 0:
            return current
        tokens = torch.cat([history, current[:, None]], dim=1) + self.time_embedding[-(history.shape[1] + 1):]
        padding = torch.cat([~history_valid, history_valid.new_zeros(history_valid.shape[0], 1)], dim=1)
        per_agent = self.history_encoder(tokens, src_key_padding_mask=padding)[:, -1]  # the current token
        mask = None if agent_valid is None else ~agent_valid[None]
        return self.agent_interaction(per_agent[None], src_key_padding_mask=mask)[0]


class TrajectoryDecoder(nn.Module):
    """K future modes of T steps per agent: per-step xy displacements (metres), summed over time,
    relative to the agent's current centre, and one logit per mode.

    Forward: features (A, E). Returns trajectories (A, K, T, 2) m relative to the agent,
    mode_logits (A, K).
    """

    def __init__(self, embed_dims: int = 256, num_modes: int = 6, num_steps: int = 12) -> None:
        super().__init__()
        self.num_modes, self.num_steps = num_modes, num_steps
        self.trunk = nn.Sequential(nn.Linear(embed_dims, embed_dims), nn.ReLU(inplace=True),
                                   nn.Linear(embed_dims, embed_dims), nn.ReLU(inplace=True))
        self.displacements = nn.Linear(embed_dims, num_modes * num_steps * 2)
        self.mode_logits = nn.Linear(embed_dims, num_modes)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.trunk(features)
        steps = self.displacements(x).view(-1, self.num_modes, self.num_steps, 2)
        return steps.cumsum(dim=2), self.mode_logits(x)
