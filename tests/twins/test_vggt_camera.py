"""The VGGT twin's camera head reading the mean patch token (``camera_patch_mean``)."""

import torch

from primeify.twins.vggt import CameraHead


def test_patch_mean_is_added_to_the_camera_token() -> None:
    torch.manual_seed(0)
    plain = CameraHead(32, trunk_depth=1, num_heads=2, fl_act="exp")
    pooled = CameraHead(32, trunk_depth=1, num_heads=2, fl_act="exp", patch_mean_from=5)
    pooled.load_state_dict(plain.state_dict())
    tokens = torch.randn(2, 3, 11, 32, generator=torch.Generator().manual_seed(1))  # (B, S, P, C): 5 special + 6 patches
    summed = tokens.clone()
    summed[:, :, 0] += tokens[:, :, 5:].mean(2)  # what the pooled head sees, given to the plain one
    with torch.no_grad():
        for a, b in zip(pooled([tokens]), plain([summed])):
            torch.testing.assert_close(a, b)
        # the registers (tokens 1-4) are not patches: changing them leaves the pooled head's input as it was
        other = tokens.clone()
        other[:, :, 1:5] += 1.0
        torch.testing.assert_close(pooled([other])[-1], pooled([tokens])[-1])
        other[:, :, 7] += torch.randn(32, generator=torch.Generator().manual_seed(2))  # one patch does change it
        assert not torch.allclose(pooled([other])[-1], pooled([tokens])[-1])
