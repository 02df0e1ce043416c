"""`cbm normals MODEL_OR_INPUT --out normals.png|.exr`: photometric stereo on the direct component.

Normal map files: RGBA; RGB = normal (x right, y up in the image, z toward the camera) -- as ``(n + 1) / 2``
in a 16-bit PNG, as the raw components in a float EXR -- and A = 1 where the normal is valid, 0 where not.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("normals", help="surface normals by (robust) photometric stereo on the direct component")
    p.add_argument("source", help="an INPUT (.lp, session, cbm separate output) or a MODEL (folder, .ptm, .rti)")
    p.add_argument("--out", required=True, help="normal map: .png (16-bit) or .exr (float)")
    p.add_argument("--albedo", help="also write the albedo image here (.exr or .png)")
    p.add_argument("--classic", action="store_true", help="plain least squares (no shadow/highlight rejection)")
    p.add_argument("--component", choices=("direct", "full"), default="direct",
                   help="direct (default, where the input was separated / the model has one) or full images")
    p.add_argument("--lights", type=int, default=60, help="lights to render a MODEL at when it has no fit lights")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from cbm.errors import InputError
    from cbm.io.images import write_image
    from cbm.normals import encode_normal_exr, encode_normal_png, photometric_stereo

    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in (".png", ".exr"):
        raise InputError(f"--out {out}: expected a .png or .exr file name")
    images, lights, valid = _stack(args.source, args.component, args.lights)
    nm = photometric_stereo(images, lights, valid, robust=not args.classic)
    write_image(out, encode_normal_png(nm) if ext == ".png" else encode_normal_exr(nm))
    if args.albedo:
        a = Path(args.albedo)
        alb = nm.albedo if a.suffix.lower() == ".exr" else np.clip(nm.albedo * 65535 + 0.5, 0, 65535).astype(
            np.uint16)
        write_image(a, alb)
    print(f"{out}: {int(nm.valid.sum())}/{nm.valid.size} valid normals")
    return 0


def _stack(source: str, component: str, n_lights: int):  # type: ignore[no-untyped-def]
    """(images (N, H, W, C) linear, light_dirs (N, 3), valid (N, H, W) or None) of an input or a model."""
    from pathlib import Path

    import numpy as np

    p = Path(source)
    is_model = (p / "model.json").is_file() or p.suffix.lower() in (".ptm", ".rti") or p.name == "model.json"
    if not is_model:
        from cbm.io.inputs import read_input

        inp = read_input(p)
        imgs = inp.direct if component == "direct" or inp.global_ is None else inp.total()
        return imgs, np.asarray(inp.light_dirs, np.float64), inp.valid
    from cbm.io.loaders import load_any
    from cbm.transcode import hemisphere_lights

    model = load_any(p)
    lights = model.light_dirs if len(model.light_dirs) >= 6 else hemisphere_lights(n_lights, 15.0)
    fitted = model.fitted
    if component == "direct" and hasattr(fitted, "render_direct"):
        imgs = np.concatenate([fitted.render_direct(lights[i:i + 8]) for i in range(0, len(lights), 8)])
    else:
        imgs = model.render(lights, encoded=False)
    return np.asarray(imgs, np.float32), np.asarray(lights, np.float64), None
