"""``fusionloc import photos|rosbag``: drive folders from what a user has (registered by fusionloc.cli)."""

from __future__ import annotations

from pathlib import Path

import typer

from fusionloc.datasets.importers.common import DEFAULT_MAX_SIDE_PX

SOURCE_CRS_HELP = "The model's CRS where the file names none or an unknown one (e.g. EPSG:28992); the drive's CRS."


def register(app: typer.Typer) -> None:
    imp = typer.Typer(help="Make a drive folder from geotagged photos or a ROS bag (then `fusionloc run DRIVE`).",
                      no_args_is_help=True)
    app.add_typer(imp, name="import")

    @imp.command()
    def photos(
        src: Path = typer.Argument(..., help="Folder of geotagged photos (JPEG, PNG, TIFF, WebP with EXIF GPS)."),
        model: Path = typer.Option(..., "--model", help="City model (CityGML/CityJSON) the drive is for: its CRS "
                                                        "is the drive's."),
        out: Path = typer.Option(..., "--out", help="Drive folder to write."),
        calibration: Path = typer.Option(None, "--calibration", help="Camera calibration: OpenCV YAML/JSON, COLMAP "
                                                                     "cameras.txt or AliceVision cameras.sfm "
                                                                     "(default: EXIF focal length)."),
        max_side: int = typer.Option(DEFAULT_MAX_SIDE_PX, "--max-side", min=0,
                                     help="Scale images so the longer side is at most this (px; 0 = keep)."),
        height: str = typer.Option("auto", "--height", help="GNSS height: exif, ground (model ground + 1.5 m) or "
                                                            "auto (EXIF unless missing or >10 m off the ground)."),
        force: bool = typer.Option(False, "--force", help="Overwrite a drive folder already at --out."),
        reference: Path = typer.Option(None, "--reference", help="TUM file of true camera poses T_world_cam in the "
                                                                 "model's CRS, timed in UTC seconds (for evaluation)."),
        source_crs: str = typer.Option(None, "--source-crs", help=SOURCE_CRS_HELP),
    ):
        """A drive folder from geotagged photos: each photo a frame with its own GNSS fix, handheld platform.

        Example: fusionloc import photos DCIM/ --model city.gml --out drives/walk && fusionloc run drives/walk
        """
        from fusionloc.datasets.importers.photos import import_photos

        res = import_photos(src, model, out, calibration=calibration, max_side=max_side or None, height=height,
                            force=force, reference=reference, source_crs=source_crs)
        typer.echo(res.text())

    @imp.command()
    def rosbag(
        bag: Path = typer.Argument(..., help="ROS 1 .bag file or ROS 2 bag folder (or its .db3/.mcap file)."),
        out: Path = typer.Option(..., "--out", help="Drive folder to write."),
        model: Path = typer.Option(None, "--model", help="City model: the drive takes its CRS and lists it "
                                                         "(default: the UTM zone of the first fix, no model)."),
        image_topic: str = typer.Option(None, "--image-topic", help="sensor_msgs Image or CompressedImage topic "
                                                                    "(default: the only one)."),
        gnss_topic: str = typer.Option(None, "--gnss-topic", help="sensor_msgs NavSatFix topic (default: the only "
                                                                  "one)."),
        camera_info_topic: str = typer.Option(None, "--camera-info-topic", help="sensor_msgs CameraInfo topic "
                                                                                "(default: the only one)."),
        calibration: Path = typer.Option(None, "--calibration", help="Camera calibration file instead of "
                                                                     "CameraInfo."),
        max_side: int = typer.Option(DEFAULT_MAX_SIDE_PX, "--max-side", min=0,
                                     help="Scale images so the longer side is at most this (px; 0 = keep)."),
        every: int = typer.Option(1, "--every", min=1, help="Keep every N-th image."),
        platform: str = typer.Option("vehicle", "--platform", help="What carried the camera: vehicle or handheld "
                                                                   "(written to the drive for `fusionloc run`)."),
        force: bool = typer.Option(False, "--force", help="Overwrite a drive folder already at --out."),
        source_crs: str = typer.Option(None, "--source-crs", help=SOURCE_CRS_HELP),
    ):
        """A drive folder from a ROS 1 or ROS 2 bag: images, NavSatFix GNSS with its covariance, CameraInfo.

        Example: fusionloc import rosbag drive.bag --model city.gml --out drives/bag && fusionloc run drives/bag
        """
        from fusionloc.datasets.importers.rosbag import import_rosbag

        res = import_rosbag(bag, out, model=model, image_topic=image_topic, gnss_topic=gnss_topic,
                            camera_info_topic=camera_info_topic, calibration=calibration,
                            max_side=max_side or None, every=every, platform=platform, force=force,
                            source_crs=source_crs)
        typer.echo(res.text())
