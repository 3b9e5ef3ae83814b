# rl-zoo3 hyperparameters of sb3-mwm's mwm (python -m sb3_mwm.zoo train --algo mwm --env ID).
# Written by sb3_mwm.zoo.hyperparams_yaml; the paper's presets and budgets (n_timesteps: policy steps,
# action repeat 2). The CPU-sized preset: -params preset:"'small'"; any MWMConfig field likewise.
MetaWorldAssembly-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1000000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldBasketball-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldBinPicking-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldBoxClose-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldButtonPress-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldButtonPressTopdown-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldButtonPressTopdownWall-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldButtonPressWall-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldCoffeeButton-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldCoffeePull-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldCoffeePush-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDialTurn-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDisassemble-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDoorClose-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDoorLock-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDoorOpen-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDoorUnlock-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDrawerClose-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldDrawerOpen-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldFaucetClose-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldFaucetOpen-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldHammer-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldHandInsert-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1000000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldHandlePress-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldHandlePressSide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldHandlePull-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldHandlePullSide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldLeverPull-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPegInsertSide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPegUnplugSide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPickOutOfHole-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1000000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPickPlace-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1000000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPickPlaceWall-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPlateSlide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPlateSlideBack-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPlateSlideBackSide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPlateSlideSide-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPush-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1000000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPushBack-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1000000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldPushWall-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldReach-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldReachWall-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldShelfPlace-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldSoccer-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldStickPull-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldStickPush-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 1500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldSweep-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldSweepInto-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 500000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldWindowClose-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
MetaWorldWindowOpen-v2:
  policy: MWMPolicy
  preset: metaworld
  n_timesteps: 250000
  monitor_kwargs: dict(info_keywords=('is_success',))
DMCAcrobotSwingup-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCCartpoleBalance-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCCartpoleBalanceSparse-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCCartpoleSwingup-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCCartpoleSwingupSparse-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCCheetahRun-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCCupCatch-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCFingerSpin-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCFingerTurnEasy-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCFingerTurnHard-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCHopperHop-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCHopperStand-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCPendulumSwingup-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCQuadrupedRun-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCQuadrupedWalk-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCReacherEasy-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCReacherHard-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCWalkerRun-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCWalkerStand-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
DMCWalkerWalk-v0:
  policy: MWMPolicy
  preset: dmc
  n_timesteps: 250000
