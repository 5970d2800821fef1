# The hammering task: the striking face on the nail's top, the head's axis along the nail.
hammering: [point_to_point(hammer.face_center, nail.top), parallel(hammer.head_axis, nail.axis)]
