"""POST /scene bodies shaped as the Rust client (src/deploy/twin.rs) sends them."""

PALETTE = {"red": (200, 40, 40), "green": (40, 170, 60), "blue": (40, 70, 210),
           "white": (235, 235, 235), "orange": (240, 130, 30)}


def cube(name, colour, x, y, yaw=0.0, z=0.02, half=0.02):
    return {"name": name, "class": f"cube_{colour}", "kind": "cube", "pos": [x, y, z],
            "yaw": yaw, "rgb": [c / 255 for c in PALETTE[colour]],
            "half_extents": [half, half, half], "mass": 0.045}


def plate(name, colour, x, y, radius=0.055, half_height=0.006):
    return {"name": name, "class": f"plate_{colour}", "kind": "plate",
            "pos": [x, y, half_height], "yaw": 0.0, "rgb": [c / 255 for c in PALETTE[colour]],
            "radius": radius, "half_height": half_height, "mass": 0.1}


def scene(objects, target="object0", seed=7):
    return {"seed": seed, "task": "pick", "target": target, "lift_height_m": 0.05,
            "displace_tol_m": 0.02, "objects": objects}


def three_cubes_two_plates():
    return scene([cube("object0", "red", 0.45, 0.05, 0.3), cube("object1", "green", 0.38, -0.15),
                  cube("object2", "blue", 0.55, 0.18), plate("object3", "white", 0.52, -0.08),
                  plate("object4", "orange", 0.33, 0.15, radius=0.05)])
