"""Action-queue timeline of RecedingHorizonPolicy with a fake predictor, single and batched envs, with resets."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from agents.receding_horizon import RecedingHorizonPolicy

torch.set_num_threads(1)


class CounterEnv(EnvBase):
    """Batch of envs whose observation ``agent_pos`` is [episode id, step in episode]; env i ends after lengths[i]."""

    def __init__(self, lengths, action_dim=2):
        super().__init__(batch_size=torch.Size([len(lengths)]))
        self.lengths = torch.tensor(lengths)
        n = len(lengths)
        self.observation_spec = Composite(agent_pos=Unbounded((n, 2)), shape=(n,))
        self.action_spec = Bounded(-1e6, 1e6, (n, action_dim))
        self.reward_spec = Unbounded((n, 1))
        self.step_count = torch.zeros(n, dtype=torch.long)
        self.episode = torch.zeros(n, dtype=torch.long)
        self.executed = []  # (env, episode, step, action) per env step

    def _obs(self):
        return torch.stack([self.episode, self.step_count], -1).float()

    def _reset(self, td):
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if td is not None and "_reset" in td.keys():
            mask = td["_reset"].reshape(-1)
        self.episode = torch.where(mask & (self.step_count > 0), self.episode + 1, self.episode)
        self.step_count = torch.where(mask, 0, self.step_count)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({"agent_pos": self._obs(), "done": done, "terminated": done.clone()}, self.batch_size)

    def _step(self, td):
        for i in range(self.batch_size[0]):
            self.executed.append((i, int(self.episode[i]), int(self.step_count[i]), td["action"][i].clone()))
        self.step_count = self.step_count + 1
        done = (self.step_count >= self.lengths).unsqueeze(-1)
        return TensorDict({"agent_pos": self._obs(), "reward": torch.zeros(*self.batch_size, 1),
                           "done": done, "terminated": done.clone()}, self.batch_size)

    def _set_seed(self, seed):
        return seed


class ChunkRecorder:
    """Fake predictor: chunk[j] = [planning step of the newest frame, j] + 100*episode; records obs windows."""

    def __init__(self, horizon):
        self.horizon = horizon
        self.calls = []

    def __call__(self, obs):
        pos = obs["agent_pos"]  # [M, To, 2] = (episode, step)
        self.calls.append(pos.clone())
        m = pos.shape[0]
        j = torch.arange(self.horizon).float()
        newest = pos[:, -1]  # [M, 2]
        return torch.stack([newest[:, 1:2].expand(m, self.horizon) + 100 * newest[:, 0:1], j.expand(m, -1)], -1)


@pytest.mark.parametrize("n_obs, n_act, horizon", [(2, 3, 4), (2, 8, 16), (1, 2, 2)])
def test_timeline_single_env(n_obs, n_act, horizon):
    env = TransformedEnv(CounterEnv([10]), InitTracker())
    pred = ChunkRecorder(horizon)
    policy = RecedingHorizonPolicy(pred, ["agent_pos"], n_obs, n_act)
    env.rollout(10, policy)
    executed = env.base_env.executed
    assert len(executed) == 10
    for _, _, step, action in executed:
        plan_step = (step // n_act) * n_act
        # action = chunk[To-1 + (step - plan_step)] of the chunk planned at plan_step
        assert action.tolist() == [plan_step, n_obs - 1 + step - plan_step]
    # the obs window at each planning step: frames plan_step-To+1 .. plan_step, clamped at 0 (repeated first frame)
    assert len(pred.calls) == -(-10 // n_act)
    for k, window in enumerate(pred.calls):
        plan = k * n_act
        expected = [max(0, plan - n_obs + 1 + i) for i in range(n_obs)]
        assert window[0, :, 1].tolist() == expected


def test_timeline_batched_envs_with_reset_through_collector():
    """Env 0 ends after 5 steps and restarts; env 1 runs on. Each env keeps its own queue and history."""
    n_obs, n_act, horizon = 2, 3, 4
    env = TransformedEnv(CounterEnv([5, 100]), InitTracker())
    pred = ChunkRecorder(horizon)
    policy = RecedingHorizonPolicy(pred, ["agent_pos"], n_obs, n_act)
    collector = Collector(env, policy, frames_per_batch=24, total_frames=24)
    data = next(iter(collector))
    collector.shutdown()
    assert data.shape == (2, 12)
    for env_id, episode, step, action in env.base_env.executed:
        plan_step = (step // n_act) * n_act
        assert action.tolist() == [plan_step + 100 * episode, n_obs - 1 + step - plan_step], (env_id, step)
    # env 0's second episode starts from a fresh history: its first window repeats frame (episode 1, step 0)
    windows = torch.cat(pred.calls)
    restart = windows[(windows[:, -1, 0] == 1) & (windows[:, -1, 1] == 0)]
    assert restart.shape[0] == 1
    assert restart[0].tolist() == [[1.0, 0.0], [1.0, 0.0]]
    # a mid-episode window holds the previous and current frames
    mid = windows[(windows[:, -1, 0] == 0) & (windows[:, -1, 1] == 6)]
    assert mid[0].tolist() == [[0.0, 5.0], [0.0, 6.0]]


def test_real_diffusion_policy_rollout_is_reproducible():
    from agents.diffusion_policy import DiffusionPolicy
    from agents.networks.conditional_unet1d import ConditionalUnet1D
    from encoders.observation import ObservationEncoder
    from encoders.state import StateEncoder

    torch.manual_seed(0)
    enc = ObservationEncoder({"agent_pos": StateEncoder(2, (16,))}, {"agent_pos": (2,)}, n_obs_steps=2)
    policy = DiffusionPolicy(enc, ConditionalUnet1D(2, enc.out_dim, 16, (16, 32, 64)), 2, 4, 2, 3,
                             prediction_type="sample").eval()
    runs = []
    for _ in range(2):
        env = TransformedEnv(CounterEnv([4, 6]), InitTracker())
        rh = RecedingHorizonPolicy.from_policy(policy, generator=torch.Generator().manual_seed(7))
        runs.append(env.rollout(7, rh, break_when_any_done=False))
    assert runs[0]["action"].shape == (2, 7, 2)
    assert torch.equal(runs[0]["action"], runs[1]["action"])
    assert runs[0]["obs", "agent_pos"].shape == (2, 7, 2, 2)


def test_missing_init_tracker_is_a_clear_error():
    env = CounterEnv([5])
    policy = RecedingHorizonPolicy(ChunkRecorder(4), ["agent_pos"], 2, 3)
    with pytest.raises(KeyError, match="InitTracker"):
        env.rollout(3, policy)
