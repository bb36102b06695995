"""Open a torchsph run in ParaView with sensible defaults (run with ``pvpython``).

    pvpython tools/paraview_open.py RUN.xdmf                 # interactive window
    xvfb-run -a pvpython tools/paraview_open.py RUN.xdmf --png out.png [--t T] [--glyphs]
    pvpython tools/paraview_open.py RUN.xdmf --state out.pvsm  # a state file for the GUI

RUN is a run's ``.xdmf`` (serial, gathered or per-rank). The script opens it with ParaView's
default XDMF3 reader, colours the fluid (kind = 0) by ``speed`` (|v| [m/s], computed where the
run file has none), shows the walls (kind = 1) grey (translucent in 3-D), both as points 4 px
large (2-D runs in the x-y plane, 3-D ones in an oblique side view, z up), with ``--glyphs``
arrows along the velocity ``v`` (3 components in 2-D too: stored with z = 0; files written
before that are padded here), and either renders a PNG (``--png``; at time ``--t`` [s], the
last frame by default), saves a state (``--state``) or opens an interactive view.
"""

import argparse
import os

from paraview import simple


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("xdmf")
    ap.add_argument("--png", help="render this PNG and exit")
    ap.add_argument("--state", help="save a ParaView state file and exit")
    ap.add_argument("--t", type=float, help="time [s] to show (default: the last frame)")
    ap.add_argument("--point-size", type=float, default=4.0)
    ap.add_argument("--glyphs", action="store_true", help="arrows along v on the fluid")
    return ap.parse_args()


def _pipeline(path):
    """Reader -> merged blocks -> speed (and v padded to 3 components for old 2-D files) ->
    fluid / wall parts."""
    reader = simple.Xdmf3ReaderS(FileName=[os.path.abspath(path)])  # absolute: Xdmf3 resolves
    reader.UpdatePipelineInformation()  # the HDF5 paths against the folder of the name given
    merged = simple.MergeBlocks(Input=reader)
    merged.UpdatePipeline(max(reader.TimestepValues or [0.0]))
    info = merged.PointData
    bounds = merged.GetDataInformation().GetBounds()
    dim3 = bounds[5] > bounds[4]  # z extent: 2-D runs lie in z = 0
    velocity = merged
    if info["v"].GetNumberOfComponents() == 2:  # a 2-D file written before v had 3 components
        velocity = simple.Calculator(Input=merged, ResultArrayName="v")
        velocity.Function = "v_X*iHat + v_Y*jHat"
    speed = velocity
    if "speed" not in info.keys():
        speed = simple.Calculator(Input=velocity, ResultArrayName="speed", Function="mag(v)")
    fluid = simple.Threshold(Input=speed, Scalars=["POINTS", "kind"])
    fluid.LowerThreshold, fluid.UpperThreshold = 0, 0
    walls = simple.Threshold(Input=speed, Scalars=["POINTS", "kind"])
    walls.LowerThreshold, walls.UpperThreshold = 1, 1
    return reader, fluid, walls, dim3


def _glyphs(fluid, view) -> None:
    """Arrows along ``v`` on every fluid particle, scaled by |v|, coloured by speed."""
    arrows = simple.Glyph(Input=fluid, GlyphType="Arrow")
    arrows.OrientationArray = ["POINTS", "v"]
    arrows.ScaleArray = ["POINTS", "speed"]
    arrows.GlyphMode = "All Points"
    x0, x1, y0, y1, _, _ = fluid.GetDataInformation().GetBounds()
    vmax = max(fluid.PointData["speed"].GetRange()[1], 1e-12)
    arrows.ScaleFactor = 0.08 * max(x1 - x0, y1 - y0) / vmax  # the fastest: 8 % of the fluid
    shown = simple.Show(arrows, view)
    simple.ColorBy(shown, ("POINTS", "speed"))


def _show(fluid, walls, view, point_size: float, dim3: bool) -> None:
    wall = simple.Show(walls, view)
    wall.SetRepresentationType("Points")
    wall.ColorArrayName = ["POINTS", ""]
    wall.AmbientColor = wall.DiffuseColor = [0.6, 0.6, 0.6]
    wall.PointSize = point_size
    wall.Opacity = 0.15 if dim3 else 1.0  # 3-D: the fluid shows through the walls
    water = simple.Show(fluid, view)
    water.SetRepresentationType("Points")
    water.PointSize = point_size
    simple.ColorBy(water, ("POINTS", "speed"))
    water.RescaleTransferFunctionToDataRange(True, False)
    water.SetScalarBarVisibility(view, True)
    simple.GetScalarBar(simple.GetColorTransferFunction("speed"), view).Title = "|v| [m/s]"


def main() -> None:
    a = _args()
    reader, fluid, walls, dim3 = _pipeline(a.xdmf)
    view = simple.GetActiveViewOrCreate("RenderView")
    view.ViewSize = [1200, 700]
    times = list(reader.TimestepValues) or [0.0]
    t = times[-1] if a.t is None else min(times, key=lambda s: abs(s - a.t))
    view.ViewTime = t
    simple.GetAnimationScene().AnimationTime = t
    _show(fluid, walls, view, a.point_size, dim3)
    if a.glyphs:
        _glyphs(fluid, view)
    if dim3:  # oblique side view, z up
        x0, x1, y0, y1, z0, z1 = walls.GetDataInformation().GetBounds()
        c, size = [(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2], max(x1 - x0, y1 - y0, z1 - z0)
        view.CameraFocalPoint = c
        view.CameraPosition = [c[0] - 0.6 * size, c[1] - 1.6 * size, c[2] + 0.9 * size]
        view.CameraViewUp = [0, 0, 1]
    else:
        view.InteractionMode = "2D"
    simple.ResetCamera(view)
    if a.png:
        simple.SaveScreenshot(a.png, view, ImageResolution=[1200, 700])
        print(f"{a.png}: t = {t:g} s")
    elif a.state:
        simple.SaveState(a.state)
        print(a.state)
    else:
        simple.Interact(view)


if __name__ == "__main__":
    main()
