import math

import numpy as np
import pytest
import torch
from scipy import stats

from torch_restcv.sampling import AliasTable, Dim, EmitterSampler, Sampler, coordinate_system, hash_uniform
from torch_restcv.sampling.warps import square_to_uniform_triangle, uniform_triangle_to_square


class TestSampler:
    def test_replayable_and_order_independent(self):
        s = Sampler(seed=3, frame=7)
        pix = torch.arange(1000)
        a = s.get(pix, 0, 2, Dim.BSDF_U, 2)
        perm = torch.randperm(1000)
        b = s.get(pix[perm], 0, 2, Dim.BSDF_U, 2)
        assert torch.equal(a[perm], b)
        assert torch.equal(a, Sampler(3, 7).get(pix, 0, 2, Dim.BSDF_U, 2))

    def test_keys_decorrelate(self):
        pix = torch.arange(4096)
        base = Sampler(0, 0).get(pix, 0, 0, Dim.BSDF_U)[:, 0]
        for other in (Sampler(1, 0).get(pix, 0, 0, Dim.BSDF_U)[:, 0], Sampler(0, 1).get(pix, 0, 0, Dim.BSDF_U)[:, 0],
                      Sampler(0, 0).get(pix, 1, 0, Dim.BSDF_U)[:, 0], Sampler(0, 0).get(pix, 0, 1, Dim.BSDF_U)[:, 0],
                      Sampler(0, 0).get(pix, 0, 0, Dim.BSDF_V)[:, 0]):
            r = np.corrcoef(base.numpy(), other.numpy())[0, 1]
            assert abs(r) < 4 / math.sqrt(4096)
            assert not torch.equal(base, other)

    def test_uniformity(self):
        u = Sampler(5, 2).get(torch.arange(100000), 0, 0, 0, 2)
        assert u.min() >= 0 and u.max() < 1
        for c in range(2):
            assert stats.kstest(u[:, c].numpy(), "uniform").pvalue > 1e-4

    def test_hash_uniform_range(self):
        x = hash_uniform(torch.arange(50000), 17, 3)
        assert x.dtype == torch.float32 and 0 <= float(x.min()) and float(x.max()) < 1


def test_coordinate_system_orthonormal():
    n = torch.randn(10000, 3, dtype=torch.float64)
    n = torch.cat([n, torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [-0.0, -0.0, -1.0], [1.0, 0, -0.0]], dtype=torch.float64)])
    n = n / n.norm(dim=-1, keepdim=True)
    s, t = coordinate_system(n)
    for a, b in ((s, t), (s, n), (t, n)):
        assert (a * b).sum(-1).abs().max() < 1e-12
    assert ((s.norm(dim=-1) - 1).abs().max()) < 1e-12
    assert torch.allclose(torch.cross(s, t, dim=-1), n, atol=1e-12)


def test_triangle_warp_roundtrip_and_uniform():
    u = torch.rand(20000, 2, dtype=torch.float64)
    b = square_to_uniform_triangle(u)
    assert (b >= 0).all() and (b.sum(-1) <= 1 + 1e-12).all()
    assert torch.allclose(uniform_triangle_to_square(b), u, atol=1e-9)
    # uniform on the triangle: the fraction in the sub-triangle b1 > 1/2 is 1/4
    frac = float((b[:, 0] > 0.5).double().mean())
    assert abs(frac - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 20000)


class TestAlias:
    def test_matches_pmf_chi2(self):
        w = torch.tensor([1.0, 0.0, 3.0, 0.5, 10.0, 2.0])
        t = AliasTable(w)
        idx = t.sample(Sampler(1, 1).get(torch.arange(200000), 0, 0, 0)[:, 0])
        counts = torch.bincount(idx, minlength=6).double().numpy()
        expected = (w / w.sum()).double().numpy() * 200000
        assert counts[1] == 0
        m = expected > 0
        chi2 = ((counts[m] - expected[m]) ** 2 / expected[m]).sum()
        assert stats.chi2.sf(chi2, m.sum() - 1) > 1e-4

    @pytest.mark.parametrize("bad", [[], [0.0, 0.0], [1.0, float("nan")], [-1.0, 2.0]])
    def test_rejects_bad_weights(self, bad):
        with pytest.raises(ValueError):
            AliasTable(torch.tensor(bad))


def test_emitter_sampler_power_and_pdf():
    # two emissive triangles: areas 0.5 and 2, radiances 1 and 1 -> power 1 : 4; one non-emissive
    v = torch.tensor([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [2, 0, 1], [0, 2, 1]], [[0, 0, 2], [1, 0, 2], [0, 1, 2]]], dtype=torch.float32)
    e = torch.tensor([[1, 1, 1], [1, 1, 1], [0, 0, 0]], dtype=torch.float32)
    es = EmitterSampler(v, e)
    assert es.num_emitters == 2
    s = Sampler(0, 0)
    pix = torch.arange(100000)
    ls = es.sample(s.get(pix, 0, 0, 0)[:, 0], s.get(pix, 0, 0, 1, 2))
    frac = float((ls.tri == 1).float().mean())
    assert abs(frac - 0.8) < 4 * math.sqrt(0.16 / 100000)
    # area pdf is constant = 1 / total emitting area for power-uniform radiance
    assert torch.allclose(ls.pdf_area, torch.full_like(ls.pdf_area, 1 / 2.5), rtol=1e-5)
    assert torch.allclose(es.pdf_area(torch.tensor([0, 1, 2])), torch.tensor([0.4, 0.4, 0.0]), rtol=1e-5)
    # points lie on their triangles (z plane)
    assert torch.allclose(ls.p[:, 2], v[ls.tri, 0, 2])


def test_host_integer_hash_equals_the_tensor_hash():
    # The Sampler folds (seed, frame) on host integers with mix32; it must give the tensor mix32's bits, including
    # for keys above 32 bits (masked) and the words whose products wrap past 2^63 in int64.
    from torch_restcv.sampling.rng import _MASK, mix32

    g = torch.Generator().manual_seed(11)
    keys = torch.randint(0, 1 << 62, (4096,), generator=g).tolist() + [0, 1, _MASK, _MASK + 1, (1 << 63) - 1]
    want = mix32(torch.tensor(keys, dtype=torch.int64)).tolist()
    assert [mix32(k) for k in keys] == want
    for seed, frame in ((0, 0), (7, 3), ((1 << 31) - 1, 123456), (2 ** 31 + 5, 2 ** 30)):
        old = int(mix32(torch.tensor(int(mix32(torch.tensor(seed & _MASK))) ^ (frame & _MASK))))
        assert Sampler(seed, frame)._prefix == old
