"""Training pieces: losses (`losses`) and pseudo-labels (`pseudo_labels`)."""

from segprep.train.losses import (
    LossConfig,
    LossOutput,
    combined_loss,
    cross_entropy,
    gamma_schedule,
    lovasz_softmax,
    semantic_loss,
)
from segprep.train.pseudo_labels import (
    ENTROPY_THRESHOLDS,
    PerspectivePseudoLabels,
    SegmentPseudoLabels,
    confidence_sampler,
    entropy,
    no_sam_pseudo_labels,
    perspective_pseudo_labels,
)

__all__ = [
    "ENTROPY_THRESHOLDS",
    "LossConfig",
    "LossOutput",
    "PerspectivePseudoLabels",
    "SegmentPseudoLabels",
    "combined_loss",
    "confidence_sampler",
    "cross_entropy",
    "entropy",
    "gamma_schedule",
    "lovasz_softmax",
    "no_sam_pseudo_labels",
    "perspective_pseudo_labels",
    "semantic_loss",
]
