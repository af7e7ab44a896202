"""The dual-branch hand decoder (paper §3.3): one module per part, assembled in `model`."""

from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.model import DecoderOutput, HandDecoder, count_parameters, paper_parameter_count

__all__ = ["DecoderConfig", "DecoderOutput", "HandDecoder", "count_parameters", "paper_parameter_count"]
