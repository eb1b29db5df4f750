"""The shared vocabulary of every gcrl process: messages, keys, encoding, config types."""

from protocol.codec import ProtocolError
from protocol.configuration import ConfigError, load_config
from protocol.config import SystemConfig

__all__ = ["ConfigError", "ProtocolError", "SystemConfig", "load_config"]
