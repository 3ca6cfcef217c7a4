"""The file layout's fixed names and byte layouts, and the error every damaged or mismatching file raises."""

from __future__ import annotations

import struct
from typing import Any

MCAP_MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "unitac.episode"
SCENE_ATTACHMENT = "scene.xml"
INDEX_FILE = "index.json"
INDEX_FORMAT = "unitac-dataset/1"
EPISODE_FILE = "episode_{:06d}.mcap"
FOOTER_SIZE = 1 + 8 + 8 + 8 + 4
DATA_END_SIZE = 1 + 8 + 4
DATA_END_OPCODE = 0x0F
# Element types a /tactile/* message may carry. float16 halves a file (the gel fields are most of its bytes) and
# their compression time; its rounding (relative 2^-11) sits far below the gel model's noise floor, but it is
# not bit-exact, so float32 stays the default.
TACTILE_ENCODINGS = {"float32le": "<f4", "float16le": "<f2"}

RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length
MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # RECORD_HEADER then MESSAGE_FIELDS: a message record's head


class DatasetError(ValueError):
    """A dataset file is damaged or does not match the layout; names the file, the topic and the expectation."""

    def __init__(self, path: Any, topic: str | None, message: str):
        where = f"{path}" + (f", topic {topic!r}" if topic else "")
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.topic = topic
