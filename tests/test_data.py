import pytest
import torch

from tptorch import data


def _demo(T=5, skill="grasp_top", **kw):
    g = torch.Generator().manual_seed(0)
    robot = torch.randn(T, 8, generator=g, dtype=torch.float64)
    robot[:, 3:7] /= robot[:, 3:7].norm(dim=-1, keepdim=True)
    obj = torch.randn(T, 7, generator=g, dtype=torch.float64)
    obj[:, 3:7] /= obj[:, 3:7].norm(dim=-1, keepdim=True)
    return data.Demonstration(skill=skill, robot=robot, objects={"o": obj}, **kw)


def test_roundtrip(tmp_path):
    fp = {"d": torch.tensor([0.1, 0.2, 0.3, 1.0, 0, 0, 0])}
    d = _demo(free_parameters=fp, meta={"seed": 3})
    path = data.save(tmp_path / "x.npz", [d, _demo(T=7, free_parameters=fp)])
    back = data.load(path)
    assert len(back) == 2
    assert torch.equal(back[0].robot, d.robot)
    assert torch.equal(back[0].objects["o"], d.objects["o"])
    assert torch.equal(back[0].free_parameters["d"], d.free_parameters["d"])
    assert back[0].meta == {"seed": 3}
    assert back[1].length == 7


def test_bad_shapes_and_values_raise():
    with pytest.raises(ValueError, match="robot: expected shape"):
        data.Demonstration(skill="a", robot=torch.zeros(5, 7), objects={})
    r = _demo().robot.clone()
    r[2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        data.Demonstration(skill="a", robot=r, objects={})
    r = _demo().robot.clone()
    r[1, 3:7] *= 1.1
    with pytest.raises(ValueError, match="unit norm"):
        data.Demonstration(skill="a", robot=r, objects={})


def test_inconsistent_set_raises(tmp_path):
    a = _demo()
    b = data.Demonstration(skill="grasp_top", robot=a.robot, objects={})
    with pytest.raises(ValueError, match="objects"):
        data.save(tmp_path / "x.npz", [a, b])
    assert not list(tmp_path.iterdir())


def test_corrupt_file_raises(tmp_path):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(data.DemonstrationFormatError, match="not a readable"):
        data.load(p)
