"""Topics, frames and the file layout shared by the MCAP writer and reader (docs/DESIGN.md §4).

Layout of one episode, contiguous in the file and finished as one chunk of its own, in time order
(the times are :class:`~mgdata.mcap.writer.McapWriter`'s time model):

- ``/pre/rgb``, ``/pre/mask`` and, when present, ``/pre/depth``, later ``/post/rgb``,
  ``/post/mask`` and, when present, ``/post/depth`` (the post view's, since episode v1.5), as
  ``foxglove.RawImage`` (rgb8, mono8 with the mask as 0/255, 32FC1 depth) or, with
  ``image_encoding="png"``, as lossless ``foxglove.CompressedImage`` (depth stays raw: PNG holds no
  float32);
- ``/camera_info`` (``foxglove.CameraCalibration``), ``/pre/annotations`` (the grasp drawn on the
  pre image) and ``/tf`` (``foxglove.FrameTransform``: world → camera, world → gripper for every
  trajectory point), between the pre and the post images — for viewers only, the reader ignores them;
- ``/episode``: :meth:`Episode.meta` as JSON under the JSON Schema ``schemas/grasp_episode/1.json``,
  written last, so it is the episode's commit marker: the reader keeps an episode only once it has
  seen this message, and a file cut anywhere yields exactly the episodes committed before the cut.
  Files written before the time model hold the post images right after the pre images; the reader
  takes the images of an episode in any order.

Before an episode's chunk, outside any chunk, come the mesh attachments (``mesh/<mesh_hash>``,
:mod:`mgdata.episode.meshes`) of the objects it is the first to name, in a file whose ``metagrasp``
metadata says ``meshes: attached``.
"""

__all__ = ["ANNOTATION_TOPIC", "CALIBRATION_TOPIC", "CAMERA_FRAME", "EPISODE_TOPIC", "GRIPPER_FRAME", "IMAGE_TOPICS",
           "MAGIC", "MESHES_ATTACHED", "TF_TOPIC", "WORLD_FRAME"]

EPISODE_TOPIC = "/episode"
#: Episode image field → topic.
IMAGE_TOPICS = {"pre_rgb": "/pre/rgb", "pre_mask": "/pre/mask", "post_rgb": "/post/rgb",
                "post_mask": "/post/mask", "depth": "/pre/depth",
                "post_depth": "/post/depth"}
TF_TOPIC = "/tf"
CALIBRATION_TOPIC = "/camera_info"
ANNOTATION_TOPIC = "/pre/annotations"
WORLD_FRAME, CAMERA_FRAME, GRIPPER_FRAME = "world", "camera", "gripper"
#: The first (and last) bytes of every MCAP file.
MAGIC = b"\x89MCAP0\r\n"
#: The ``meshes`` value of a file's ``metagrasp`` metadata when it carries its objects' meshes
#: (attachments ``mesh/<hash>``, :mod:`mgdata.episode.meshes`); files without it carry none.
MESHES_ATTACHED = "attached"
