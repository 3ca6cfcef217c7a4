"""Episodes as MCAP files: write, read back bit-exact by topic and time window, check, list a dataset directory.

Layout (docs/DATASET.md is the full reference): one file per episode; JSON messages with JSON-schema
schemas (Foxglove and every MCAP reader decode them); one message per control step on every topic,
log_time = publish_time = the step's time in ns, `sequence` = step index; messages are grouped by topic
(each topic's messages ascend in time; indexed readers merge them); the episode metadata is the Metadata
record "unitac.episode" written before any message (so a truncated file still says what it should hold);
the scene MJCF is the attachment "scene.xml"; chunks are zstd (or lz4) compressed with CRCs, and the data
section and summary CRCs are written too, so any damaged byte is detected on a full read.

Topics:
  /camera/wrist/image, /camera/first_person/image   foxglove.RawImage (rgb8, base64 data)
  /tactile/left, /tactile/right                     unitac.TactileField (base64 little-endian float32 HWC, or float16
                                                    where written with tactile_encoding="float16le")
  /joint_states                                     unitac.JointState (position 8, velocity 8)
  /action                                           unitac.JointCommand (joint-position targets 8)
  /labels                                           unitac.ContactLabels
  /pad_wrench                                       unitac.PadWrench
  /perturbation                                     unitac.Perturbation (wrenches + perturbed/recovery flags)
  /tcot                                             foxglove.Log (the T-CoT text of the step)

Modules, each one job (imports flow down the list):
  layout      fixed names (metadata record, attachment, index and episode file names), byte layouts, DatasetError
  schemas     the JSON schemas of the message bodies; the topics and the episode fields each carries
  encode      episode arrays -> message bodies
  writer      the MCAP record writer; write_episode
  container   opening a file, reading and CRC-checking its chunks, locating damage
  decode      message bodies -> episode arrays
  reader      read_episode, read_topics, read_tcot, read_meta, describe, verify
  index       index.json entries; prune_to_tasks
  pool        writer processes and their jobs
  dataset     Dataset; write_episodes
"""

from unitac_jax.data.mcap.dataset import Dataset, write_episodes
from unitac_jax.data.mcap.index import DatasetEntry, prune_to_tasks
from unitac_jax.data.mcap.layout import (
    EPISODE_FILE,
    INDEX_FILE,
    INDEX_FORMAT,
    MCAP_MAGIC,
    METADATA_NAME,
    SCENE_ATTACHMENT,
    TACTILE_ENCODINGS,
    DatasetError,
)
from unitac_jax.data.mcap.pool import write_job, write_job_with_summary, writer_pool
from unitac_jax.data.mcap.reader import describe, read_episode, read_meta, read_tcot, read_topics, verify
from unitac_jax.data.mcap.schemas import (
    ARRAY_TOPICS,
    CAMERA_TOPICS,
    FIELD_TOPICS,
    SCHEMAS,
    TACTILE_TOPICS,
    TCOT_TOPIC,
    TOPICS,
    Topic,
)
from unitac_jax.data.mcap.writer import write_episode

__all__ = [
    "ARRAY_TOPICS",
    "CAMERA_TOPICS",
    "EPISODE_FILE",
    "FIELD_TOPICS",
    "INDEX_FILE",
    "INDEX_FORMAT",
    "MCAP_MAGIC",
    "METADATA_NAME",
    "SCENE_ATTACHMENT",
    "SCHEMAS",
    "TACTILE_ENCODINGS",
    "TACTILE_TOPICS",
    "TCOT_TOPIC",
    "TOPICS",
    "Dataset",
    "DatasetEntry",
    "DatasetError",
    "Topic",
    "describe",
    "prune_to_tasks",
    "read_episode",
    "read_meta",
    "read_tcot",
    "read_topics",
    "verify",
    "write_episode",
    "write_episodes",
    "write_job",
    "write_job_with_summary",
    "writer_pool",
]
