import torch

from forge_tree.modules.diffusion.normalizer import Normalizer


def test_standard_statistics_and_clip_hand_computed():
    x = torch.tensor([[0.0, 10.0], [2.0, 10.0], [4.0, 10.0]])
    norm = Normalizer.from_data(x)
    torch.testing.assert_close(norm.mean, torch.tensor([2.0, 10.0]))
    # population std of (0, 2, 4) is sqrt(8/3); a constant feature is centred, not scaled
    torch.testing.assert_close(norm.std, torch.tensor([(8 / 3) ** 0.5, 1.0]))
    assert norm.normalize(torch.tensor([100.0, 10.0])).tolist() == [3.0, 0.0]
    z = norm.normalize(x)
    torch.testing.assert_close(norm.denormalize(z), x)
    again = Normalizer.from_state_dict(norm.state_dict())
    torch.testing.assert_close(again.normalize(x), z)
