"""WindowSampler: exact padding/masks at episode starts and ends on a synthetic table with known values."""

import pytest
import torch
from tensordict import TensorDict

from envs.window_sampler import WindowSampler, episode_table, split_episodes

torch.set_num_threads(1)

LENGTHS = (5, 2, 9)  # actions per episode; each episode also has a terminal-observation row


def synthetic_table(lengths=LENGTHS, terminal=True):
    """Rows with values that encode (episode, step): obs = 100*e + step, action = 100*e + step + 0.5."""
    rows = []
    for e, L in enumerate(lengths):
        for t in range(L + int(terminal)):
            rows.append((e + 10, t, terminal and t == L))  # ids 10.. to catch id/position mix-ups
    ep = torch.tensor([r[0] for r in rows])
    st = torch.tensor([r[1] for r in rows])
    term = torch.tensor([r[2] for r in rows])
    code = (100 * ep + st).float()
    n = len(rows)
    action = torch.stack([code + 0.5, -(code + 0.5)], -1)
    action[term] = 0.0
    return TensorDict(
        {
            "episode": ep,
            "step": st,
            "is_terminal_obs": term.unsqueeze(-1),
            "agent_pos": code.unsqueeze(-1).expand(n, 3).clone(),
            "point_cloud": code.view(n, 1, 1).expand(n, 4, 6).clone(),
            "action": action,
        },
        batch_size=[n],
    )


def reference_windows(lengths, To, Tp, Ta, terminal=True):
    """Brute-force Diffusion Policy windows: list of dicts with expected codes and masks."""
    out = []
    for e, L in enumerate(lengths):
        eid = e + 10
        for s in range(-(To - 1), min(L - Tp + Ta - 1, L - To) + 1):
            t = s + To - 1
            obs = [100 * eid + min(max(i, 0), L - 1) for i in range(s, s + To)]
            act = [100 * eid + min(max(i, 0), L - 1) + 0.5 for i in range(s, s + Tp)]
            pad = [not (0 <= i <= L - 1) for i in range(s, s + Tp)]
            last = L if terminal else L - 1
            out.append(
                {
                    "ep": eid,
                    "t": t,
                    "obs": obs,
                    "act": act,
                    "pad": pad,
                    "next": 100 * eid + min(t + 1, last),
                    "next_pad": t + 1 > last,
                }
            )
    return out


def all_windows(sampler):
    return sampler.batch(torch.arange(sampler.num_windows))


@pytest.mark.parametrize("To,Tp,Ta", [(2, 4, 3), (2, 16, 8), (1, 1, 1), (3, 5, 2)])
@pytest.mark.parametrize("terminal", [True, False])
def test_windows_match_reference(To, Tp, Ta, terminal):
    table = synthetic_table(terminal=terminal)
    sampler = WindowSampler(table, n_obs_steps=To, horizon=Tp, n_action_steps=Ta, batch_size=4, seed=0)
    ref = reference_windows(LENGTHS, To, Tp, Ta, terminal)
    assert sampler.num_windows == len(ref)
    b = all_windows(sampler)
    got = sorted(zip(b["episode"].tolist(), b["step"].tolist(), range(len(ref))), key=lambda x: (x[0], x[1]))
    ref = sorted(ref, key=lambda r: (r["ep"], r["t"]))
    for (ep, t, i), r in zip(got, ref):
        assert (ep, t) == (r["ep"], r["t"])
        assert b["obs", "agent_pos"][i, :, 0].tolist() == r["obs"]
        assert b["obs", "point_cloud"][i, :, 2, 5].tolist() == r["obs"]
        assert b["action"][i, :, 0].tolist() == r["act"]
        assert b["action"][i, :, 1].tolist() == [-a for a in r["act"]]
        assert b["action_is_pad"][i].tolist() == r["pad"]
        assert b["next_obs", "agent_pos"][i, 0].item() == r["next"]
        assert b["next_is_pad"][i].item() == r["next_pad"]


def test_padding_at_start_and_end_explicit():
    """Spell out the first and last window of episode 0 (L=5) for To=2, Tp=4, Ta=3."""
    sampler = WindowSampler(synthetic_table(), n_obs_steps=2, horizon=4, n_action_steps=3, batch_size=2)
    b = all_windows(sampler)
    first = ((b["episode"] == 10) & (b["step"] == 0)).nonzero().item()
    assert b["obs", "agent_pos"][first, :, 0].tolist() == [1000, 1000]  # frame before start repeats frame 0
    assert b["action"][first, :, 0].tolist() == [1000.5, 1000.5, 1001.5, 1002.5]
    assert b["action_is_pad"][first].tolist() == [True, False, False, False]
    last_t = b["step"][b["episode"] == 10].max().item()
    assert last_t == 4  # s_max = L - Tp + Ta - 1 = 3 -> t = 4 = L - 1: the last real step is a current step
    last = ((b["episode"] == 10) & (b["step"] == last_t)).nonzero().item()
    assert b["obs", "agent_pos"][last, :, 0].tolist() == [1003, 1004]
    assert b["action"][last, :, 0].tolist() == [1003.5, 1004.5, 1004.5, 1004.5]
    assert b["action_is_pad"][last].tolist() == [False, False, True, True]
    assert b["next_obs", "agent_pos"][last, 0].item() == 1005  # the terminal observation row
    assert not b["next_is_pad"][last]


def test_keys_shapes_dtypes_and_device():
    sampler = WindowSampler(synthetic_table(), n_obs_steps=2, horizon=8, batch_size=5, seed=1)
    b = sampler.sample()
    assert b.batch_size == torch.Size([5])
    assert b["obs", "agent_pos"].shape == (5, 2, 3)
    assert b["obs", "point_cloud"].shape == (5, 2, 4, 6)
    assert b["action"].shape == (5, 8, 2) and b["action"].dtype == torch.float32
    assert b["action_is_pad"].shape == (5, 8) and b["action_is_pad"].dtype == torch.bool
    assert b["next_obs", "point_cloud"].shape == (5, 4, 6)
    assert b["next_is_pad"].shape == (5,)
    assert b.device == torch.device("cpu")
    no_next = WindowSampler(synthetic_table(), 2, 8, next_obs=False, batch_size=3).sample()
    assert "next_obs" not in no_next.keys() and "next_is_pad" not in no_next.keys()  # noqa: SIM118


def test_deterministic_given_seed_and_epochs_cover_all_windows():
    a = WindowSampler(synthetic_table(), 2, 4, batch_size=3, seed=7)
    b = WindowSampler(synthetic_table(), 2, 4, batch_size=3, seed=7)
    c = WindowSampler(synthetic_table(), 2, 4, batch_size=3, seed=8)
    xa, xb = a.sample(), b.sample()
    assert torch.equal(xa["action"], xb["action"])
    assert not all(torch.equal(a.sample()["action"], c.sample()["action"]) for _ in range(3))
    full = WindowSampler(synthetic_table(), 2, 4, batch_size=1, seed=0)
    seen = torch.cat([(bt["episode"] * 1000 + bt["step"]) for bt in (full.sample() for _ in range(full.num_windows))])
    assert seen.numel() == full.num_windows == seen.unique().numel()  # one epoch: every window once


def test_episode_subset_and_split():
    train, val = split_episodes(10, val_fraction=0.2, seed=0)
    assert len(val) == 2 and len(train) == 8 and not set(train) & set(val)
    assert split_episodes(10, 0.2, seed=0) == (train, val)
    assert split_episodes(synthetic_table(), 0.0) == ([10, 11, 12], [])
    sampler = WindowSampler(synthetic_table(), 2, 4, batch_size=2, episodes=[12])
    assert set(all_windows(sampler)["episode"].tolist()) == {12}
    with pytest.raises(KeyError, match="not in the demonstrations"):
        WindowSampler(synthetic_table(), 2, 4, episodes=[3])


def test_bad_input_errors():
    table = synthetic_table()
    with pytest.raises(ValueError, match="horizon"):
        WindowSampler(table, n_obs_steps=4, horizon=2)
    with pytest.raises(ValueError, match="n_action_steps"):
        WindowSampler(table, n_obs_steps=2, horizon=4, n_action_steps=4)
    with pytest.raises(KeyError, match="depth"):
        WindowSampler(table, 2, 4, keys=("depth",))
    shuffled = table[torch.tensor([1, 0, 2, 3, 4, 5])]
    with pytest.raises(ValueError, match="step"):
        episode_table(shuffled)
    with pytest.raises(ValueError, match="no valid window"):
        WindowSampler(synthetic_table(lengths=(0, 0)), n_obs_steps=2, horizon=3)


def test_memmapped_table_gathers_the_same(tmp_path):
    table = synthetic_table()
    mm = table.memmap(tmp_path / "t")
    a = WindowSampler(table, 2, 4, batch_size=4, seed=3).sample()
    b = WindowSampler(mm, 2, 4, batch_size=4, seed=3, in_memory=False).sample()
    assert (a == b).all()
    cuda = torch.cuda.is_available()
    if cuda:
        c = WindowSampler(mm, 2, 4, batch_size=4, seed=3, device="cuda").sample()
        assert c.device.type == "cuda" and (c.cpu() == a).all()
