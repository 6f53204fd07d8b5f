"""Benchmark: the real ``fmd train`` step of a training config, fp32 against bf16, with a profile of where it goes.

Unlike ``bench/precision.py`` (a random batch through the default small network), this builds the model of a
training config (``fmnet.train.loop.model_from_config``: its pose solver, Sampson refinement steps and depth
anchor), draws batches from the config's own training data (``check_data``), prepares them as the loop does
(``prepare_batch``: known poses, augmentation) and runs the loop's step: forward under the config's autocast,
``stage_loss``, backward, gradient clipping and the Adam update. One batch is drawn per stage and reused, so data
loading is not timed (``bench/generator.py`` times the data side).

Prints the CPU's low-precision capabilities, then per stage and precision the median step time over
``--reps`` (after one warm-up step) with samples/s, and with ``--profile`` the operators taking most of the self
CPU time of one profiled step.

Command (one thread, this process's CPU time)::

    python bench/train_step.py --config experiments/configs/cpu_small_wide_forward_run8.toml --threads 1 \\
        --clock cpu --precisions fp32 bf16 --profile 15
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import statistics
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="experiments/configs/cpu_small_wide_forward_run8.toml")
    p.add_argument("--stages", nargs="+", default=["flow", "depth"], help="stage names of the config to time")
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--clock", choices=["wall", "cpu"], default="cpu")
    p.add_argument("--profile", type=int, default=0, metavar="N", help="print the top N operators of one step")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config overrides")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    import torch

    torch.set_num_threads(args.threads)
    from fmnet.precision import cpu_capabilities
    from fmnet.train.config import load_config
    from fmnet.train.data import prepare_batch, step_generator
    from fmnet.train.loop import _forward_stage, _set_stage_trainable, check_data, model_from_config
    from fmnet.train.objective import stage_loss

    caps = cpu_capabilities()
    print(f"# CPU: {caps['cpu']}; avx512f {caps['avx512f']}, avx512_bf16 {caps['avx512_bf16']}, amx_bf16 "
          f"{caps['amx_bf16']}, oneDNN bf16 {caps['mkldnn_bf16']}; torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread(s), clock {args.clock}")
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    cfg = load_config(args.config, ["data.num_workers=0", "model.init=", *args.set])
    train_sets, _ = check_data(cfg)
    stages = {s.name: s for s in cfg.stages}
    rows = []
    for name in args.stages:
        if name not in stages:
            raise SystemExit(f"--stages: the config has no stage {name!r} (it has {', '.join(stages)})")
        stage = stages[name]
        ds = train_sets[stage.max_views]
        bs = cfg.stage_batch_size(stage)
        items = [ds[i] for i in range(bs)]
        batch = torch.utils.data.default_collate(items)
        optim_cfg = (cfg.optim if stage.known_pose_prob < 0 else
                     dataclasses.replace(cfg.optim, known_pose_prob=stage.known_pose_prob))
        prep = prepare_batch(batch, stage, optim_cfg, cfg.augment, step_generator(cfg.seed, 0), device="cpu")
        fwd_stage = _forward_stage(name)
        for prec in args.precisions:
            torch.manual_seed(0)
            model = model_from_config(cfg).train()
            params = _set_stage_trainable(model, name)
            opt = torch.optim.Adam(params, lr=1e-5)

            def amp(prec=prec):
                return (torch.autocast("cpu", dtype=torch.bfloat16) if prec == "bf16"
                        else contextlib.nullcontext())

            def step(model=model, opt=opt, params=params, amp=amp):
                opt.zero_grad(set_to_none=True)
                with amp():
                    out = model(prep["source"], prep["targets"], prep["K"], T_tgt_src=prep["T_in"],
                                pose_known=prep["pose_known"], view_mask=prep["view_mask"], stage=fwd_stage)
                out = {k: (v.float() if isinstance(v, torch.Tensor) else
                           [x.float() for x in v] if isinstance(v, list) else v) for k, v in out.items()}
                loss, _ = stage_loss(out, prep, name, cfg.optim)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
                opt.step()

            step()
            ts = []
            for _ in range(args.reps):
                t0 = clock()
                step()
                ts.append(clock() - t0)
            med = statistics.median(ts)
            rows.append((name, bs, prec, med))
            if args.profile:
                with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
                    step()
                print(f"\n## profile: stage {name}, {prec}, batch {bs}\n")
                print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile))
    print("\n| stage | batch | precision | step s | samples/s | / fp32 |")
    print("|---|---:|---|---:|---:|---:|")
    ref = {(n, b): s for n, b, pr, s in rows if pr == "fp32"}
    for n, b, pr, s in rows:
        r = ref.get((n, b))
        print(f"| {n} | {b} | {pr} | {s:.3f} | {b / s:.2f} | {s / r:.2f} |" if r else
              f"| {n} | {b} | {pr} | {s:.3f} | {b / s:.2f} | - |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
