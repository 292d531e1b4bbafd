"""The one geometry package: rotations, SE(3) transforms, the nuScenes frame chain, the voxel grid,
boxes. Every other file uses these functions instead of re-deriving a transform.

Conventions
- Quaternions are (w, x, y, z), as nuScenes stores them.
- A transform ``a_from_b`` is a 4 x 4 float64 matrix mapping points in frame b to frame a:
  ``p_a = a_from_b @ p_b``. Compose by matrix product: ``a_from_c = a_from_b @ b_from_c``.
- Boxes follow nuScenes: ``size = (w, l, h)`` metres, the box's x axis along its length,
  y along its width, z up; ``centre`` is the box centre.
- The voxel grid is indexed (X, Y, Z); voxel i has centre ``lower + (i + 0.5) * voxel_size``.
  Flat index = ``(ix * ny + iy) * nz + iz`` (C order of an X x Y x Z array).

Modules: ``rotations``, ``transforms`` (SE(3), the nuScenes chain, projection), ``grid``
(``VoxelGrid``), ``boxes``, ``torch_ops`` (the batched torch versions); import from here.
"""

from cam4docc.errors import GeometryError
from cam4docc.geometry.boxes import (
    box_corners,
    box_sample_points,
    boxes_overlap_bev,
    points_in_box,
    ray_box_intersection,
    voxels_in_upright_box,
)
from cam4docc.geometry.grid import (
    VoxelGrid,
)
from cam4docc.geometry.rotations import (
    ArrayLike,
    check_rotation,
    interpolate_yaw,
    matrices_to_quaternions,
    matrix_to_quaternion,
    matrix_to_yaw,
    quaternion_to_matrix,
    wrap_angle,
    yaw_to_matrix,
    yaw_to_quaternion,
)
from cam4docc.geometry.torch_ops import (
    torch_flat_voxel_index,
    torch_invert_transform,
    torch_range_image_directions,
    torch_range_image_pixels,
    torch_transform_points,
    torch_unproject,
    torch_voxel_coordinates,
)
from cam4docc.geometry.transforms import (
    compose,
    global_from_sensor,
    invert_transform,
    make_transform,
    pose_record_to_transform,
    project_to_image,
    transform_points,
    transform_to_pose_vector,
)
