"""``fusionloc model info FILE [--lod N] [--json]``: what a city model holds, as the pipeline will see it;
``fusionloc model index DIR``: the tile index of a folder of tiles."""

from __future__ import annotations

import json
from pathlib import Path

import typer

model_app = typer.Typer(help="Inspect city models (CityGML, CityJSON, OBJ, PLY) and index tile folders.",
                        no_args_is_help=True)


def format_stats(s) -> str:
    lines = [
        f"file       {s.file}",
        f"format     {s.format}",
        f"crs        {s.crs or 'none named (coordinates as written; give --source-crs)'}",
        f"buildings  {s.buildings}",
        f"triangles  {s.triangles}",
        f"lods       {', '.join(map(str, s.lods))} (in file: {', '.join(map(str, s.lods_available))})",
        f"openings   {s.openings['Window']} windows, {s.openings['Door']} doors",
        "classes    " + ", ".join(f"{k}: {v} triangles / {s.surfaces.get(k, 0)} surfaces"
                                  for k, v in s.classes.items()),
        "bbox       min " + " ".join(f"{x:.3f}" for x in s.bbox[0]) + "   max "
        + " ".join(f"{x:.3f}" for x in s.bbox[1]),
    ]
    if s.degenerate_polygons:
        lines.append(f"skipped    {s.degenerate_polygons} degenerate polygons")
    if s.buildings_without_lod:
        lines.append(f"skipped    {s.buildings_without_lod} buildings without the LoD asked for or a lower one")
    for k, v in s.warnings.items():
        lines.append(f"warning    {v} x {k}")
    return "\n".join(lines)


@model_app.command("info")
def info(
    file: Path = typer.Argument(..., help="A CityGML (.gml/.xml), CityJSON (.json/.jsonl), OBJ or PLY file."),
    lod: int | None = typer.Option(None, "--lod", min=0, max=3,
                                      help="LoD to select (a building lacking it falls back to its best lower LoD)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of text."),
    source_crs: str | None = typer.Option(None, "--source-crs",
                                             help="CRS for files that name none or an unknown one (e.g. EPSG:25832)."),
    project_crs: str | None = typer.Option(None, "--crs", help="Report in this CRS (default: the file's)."),
    generalize: bool = typer.Option(False, "--generalize-to-lod2",
                                    help="Drop LoD3 openings/installations and close their holes."),
) -> None:
    """Buildings, triangles, surfaces by class, windows and doors, LoDs, CRS and bounding box.

    Example: fusionloc model info city.gml --lod 2
    """
    from fusionloc.citymodel import model_stats

    _, s = model_stats(file, lod, generalize_to_lod2=generalize, source_crs=source_crs, project_crs=project_crs,
                       describe_without_crs=True)
    if as_json:
        typer.echo(json.dumps(s.to_json()))
    else:
        typer.echo(format_stats(s))


@model_app.command("index")
def index(
    folder: Path = typer.Argument(..., help="A folder of CityGML / CityJSON tiles (.gml, .xml, .json, .jsonl, "
                                            "optionally .gz), searched recursively."),
    crs: str | None = typer.Option(None, "--crs", help="The index's common CRS (default: the first tile's)."),
    source_crs: str | None = typer.Option(None, "--source-crs", help="CRS of tiles that name none."),
    out: Path | None = typer.Option(None, "--out", help="Index file to write (default FOLDER/tiles.json)."),
) -> None:
    """Write a tile index (per tile: bbox in the common CRS, CRS, LoDs, counts); a run whose model is the folder
    or the index loads only the tiles near the drive.

    Example: fusionloc model index tiles/    (writes tiles/tiles.json; name tiles/ as the drive's model)
    """
    from fusionloc.citymodel.tiles import INDEX_NAME, index_tiles

    idx = index_tiles(folder, crs=crs, source_crs=source_crs, out=out, progress=True)
    lods = sorted({x for t in idx["tiles"] for x in t["lods"]})
    typer.echo(f"{len(idx['tiles'])} tiles, {idx['buildings']} buildings, LoD {', '.join(map(str, lods))}, "
               f"CRS {idx['crs']} -> {out or folder / INDEX_NAME}")


def register(app: typer.Typer) -> None:
    app.add_typer(model_app, name="model")
