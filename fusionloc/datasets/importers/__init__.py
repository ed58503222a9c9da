"""Importers: drive folders (fusionloc.datasets.drive) from what a user has.

photos: geotagged photos (EXIF GNSS, time, orientation, focal length) -> a handheld drive for a city model.
rosbag: a ROS 1 or ROS 2 bag (Image/CompressedImage, NavSatFix, CameraInfo) -> a drive.
calibration: OpenCV YAML/JSON, COLMAP cameras.txt, AliceVision cameras.sfm -> one pinhole camera.
"""
