import numpy as np
import pytest
import torch

from torch_restcv.scene.camera import generate_rays, project_to_film
from torch_restcv.scene.scene import Camera
from torch_restcv.scene.transforms import look_at


@pytest.mark.parametrize("fov_axis", ["x", "y", "diagonal", "smaller", "larger"])
@pytest.mark.parametrize("res", [(64, 48), (40, 72)])
def test_rays_match_mitsuba(fov_axis, res):
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    W, H = res
    m = look_at([1, 2, 3], [0, 0.5, 0], [0, 1, 0])
    sensor = mi.load_dict({"type": "perspective", "fov": 35.0, "fov_axis": fov_axis, "near_clip": 0.05,
                           "to_world": mi.ScalarTransform4f(m.tolist()),
                           "film": {"type": "hdrfilm", "width": W, "height": H}})
    cam = Camera(to_world=torch.tensor(m), fov=35.0, fov_axis=fov_axis, width=W, height=H, near_clip=0.05)
    xy = torch.tensor([[0.5, 0.5], [W - 0.5, 0.5], [3.25, H - 2.5], [W / 2, H / 2]])
    o, d = generate_rays(cam, xy, W, H)
    for i in range(xy.shape[0]):
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.ScalarPoint2f(float(xy[i, 0]) / W, float(xy[i, 1]) / H), mi.ScalarPoint2f(0.5, 0.5))
        assert np.allclose(np.array(ray.d), d[i].numpy(), atol=1e-5), (i, np.array(ray.d), d[i])
        assert np.allclose(np.array(ray.o), o[i].numpy(), atol=1e-5)


def test_project_inverts_generate():
    m = look_at([0, 0, 5], [0, 0, 0], [0, 1, 0])
    cam = Camera(to_world=torch.tensor(m), fov=40.0, fov_axis="x", width=32, height=24)
    xy = torch.rand(100, 2) * torch.tensor([32.0, 24.0])
    o, d = generate_rays(cam, xy, 32, 24)
    p = o + d * 3.7
    back, front = project_to_film(cam, p, 32, 24)
    assert bool(front.all())
    assert torch.allclose(back, xy, atol=1e-3)
    # behind the camera
    _, front = project_to_film(cam, torch.tensor([[0.0, 0, 10]]), 32, 24)
    assert not bool(front[0])
