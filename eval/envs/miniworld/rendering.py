"""Rendering a house in MiniWorld on the CPU through headless EGL (miniworld and pyglet imported lazily)."""

from __future__ import annotations

import functools
import os

import numpy as np

from .houses import COLOURED, DOOR, LANDMARKS, room_signs


@functools.cache
def _world_class():
    """The MiniWorld env class that lays out its owner's current `house` on every reset."""
    mw, entity = _miniworld()

    class World(mw.MiniWorldEnv):
        def __init__(self, owner, **kwargs):
            self.owner = owner
            super().__init__(window_width=8, window_height=8, **kwargs)

        def _gen_world(self):
            house = self.owner.house
            rooms = [
                self.add_rect_room(x0, x1, z0, z1, wall_tex=wall, floor_tex=floor)
                for (x0, x1, z0, z1), wall, floor in zip(house.rooms, house.walls, house.floors)
            ]
            for a, b, axis, c in house.doors:
                span = {"min_z": c - DOOR / 2, "max_z": c + DOOR / 2} if axis == "x" else {}
                span = span or {"min_x": c - DOOR / 2, "max_x": c + DOOR / 2}
                self.connect_rooms(rooms[a], rooms[b], **span)
            for lm in house.landmarks:
                size = LANDMARKS[lm.kind][0]
                if lm.kind in COLOURED:
                    ent = {"box": entity.Box, "ball": entity.Ball, "key": entity.Key}[lm.kind](color=lm.color)
                else:
                    # not static: MiniWorld bakes static entities into a display list at reset, so a frame
                    # rendered without the object (zoo_sanity.GoalRemoved) would still show it
                    ent = entity.MeshEnt(mesh_name=lm.kind, height=size, static=False)
                self.place_entity(ent, pos=np.array([lm.x, 0.0, lm.z]), dir=lm.dir)
            if self.owner.signs:
                for pos, facing, text in room_signs(house):
                    self.entities.append(entity.TextFrame(pos=pos, dir=facing, str=text, height=0.25))
            self.place_agent(pos=np.array([house.rooms[0][0] + 1.0, 0.0, house.rooms[0][2] + 1.0]), dir=0.0)

    return World


def _miniworld():
    os.environ.setdefault("PYGLET_HEADLESS", "true")
    try:
        import pyglet

        pyglet.options["headless"] = True
        if "PYGLET_DEBUG_GL" not in os.environ:  # no glGetError after every GL call: same frames, rollouts ~8 % faster
            pyglet.options["debug_gl"] = False
        import miniworld.entity as entity
        import miniworld.miniworld as mw
        import miniworld.opengl as opengl
    except ImportError as err:
        raise ImportError(
            "env=miniworld needs miniworld==2.1.0 and pyglet==1.5.31 (pip install -e .) and the EGL libraries "
            "(apt-get install libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglu1-mesa libopengl0 libgbm1)"
        ) from err
    opengl.Texture.load = classmethod(_load_texture)  # rooms, entities and meshes all load through it
    return mw, entity


def texture_rows(path: str) -> np.ndarray:
    """An image file's RGBA pixels `(H, W, 4)` uint8 with the rows bottom up (GL's order)."""
    from PIL import Image

    with Image.open(path) as img:
        return np.ascontiguousarray(np.asarray(img.convert("RGBA"))[::-1])


def _load_texture(cls, path: str):
    """MiniWorld's `Texture.load` with Pillow decoding the PNG: the same GL texture (the image's RGB
    channels, mipmaps, trilinear filtering; frames identical) without pyglet's pure-Python pixel
    conversion, which took ~0.3-1 s a texture, once per process."""
    import pyglet
    from pyglet import gl

    rgba = texture_rows(path)
    height, width = rgba.shape[:2]
    tex = pyglet.image.Texture.create(width, height)
    gl.glEnable(tex.target)
    gl.glBindTexture(tex.target, tex.id)
    gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGB, width, height, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, rgba.tobytes())
    gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    return tex
