"""Semantic fields (GenDP / D3Fields): point cloud, backbone features, fusion, similarity.

Entry points: :class:`FieldsConfig`, :class:`ReferenceDescriptors`,
:class:`FieldsPipeline` (``.compute(observations) -> list[FieldsOutput]``,
``.policy_input(out) -> (K, 3 + M)``).
"""

from gendp_server.fields.backbones import (
    Backbone,
    BackboneUnavailable,
    Dinov2Backbone,
    LearnedBackbone,
    OnnxBackbone,
    RgbBackbone,
    load_backbone,
)
from gendp_server.fields.config import (
    FIELDS_CODE_VERSION,
    BackboneConfig,
    FieldsConfig,
    WorkspaceBox,
)
from gendp_server.fields.pipeline import EmptyPointCloud, FieldsOutput, FieldsPipeline
from gendp_server.fields.references import ReferenceDescriptors, ReferenceMismatch

__all__ = [
    "FIELDS_CODE_VERSION",
    "Backbone",
    "BackboneConfig",
    "BackboneUnavailable",
    "Dinov2Backbone",
    "EmptyPointCloud",
    "FieldsConfig",
    "FieldsOutput",
    "FieldsPipeline",
    "LearnedBackbone",
    "OnnxBackbone",
    "ReferenceDescriptors",
    "ReferenceMismatch",
    "RgbBackbone",
    "WorkspaceBox",
    "load_backbone",
]
