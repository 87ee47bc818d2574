# The bundled network's lineage, step by step: v1 -> v2 (run A, run B) -> probe_q0 -> long3 -> long3 + descriptor path.
# CPU: a shared 2-core machine, one job at a time, 1 torch thread, nice 19 for the long runs.
# v2 (2026-12-13): pools, probes, run A, run B
online3r-train-demo pool --out runs/pool_synth --family apartment,office,workshop --capacity 9600 --seed 21
online3r-train-demo pool --out runs/pool_val_synth --family apartment,office,workshop --capacity 192 --seed 22
online3r-train-demo pool --out runs/pool_val_neon --family neon --capacity 128 --seed 23
online3r-train-demo pool --out runs/pool_val_lowtex --family lowtex --capacity 128 --seed 24
# probes (150 steps each, same seed and pool): --preset demo-pix | --preset demo | --preset demo-pix --desc-samples 1024
online3r-train-demo train --pool runs/pool_synth --out runs/probe_pix --preset demo-pix --steps 2000 --batch 8 \
    --lr 4e-4 --warmup 60 --stop-at 150 --ckpt-every 50 --log-every 10 --no-progress --threads 1
online3r-train-demo eval --weights runs/probe_pix/last.pt --pool runs/pool_val_synth --pairs 64 --json runs/probe_pix.eval.json
# run A (demo-pix): started with --steps 2000 into runs/demo_v2, stopped at step 100 and resumed with the same
# command and --steps 1200 --max-minutes 68; stopped (SIGTERM) at step 363 and copied to runs/demo_v2a
online3r-train-demo train --pool runs/pool_synth --out runs/demo_v2 --preset demo-pix --steps 1200 --batch 8 --lr 4e-4 \
    --warmup 60 --eval-pool runs/pool_val_synth --eval-every 200 --eval-pairs 16 --ckpt-every 25 --log-every 10 \
    --max-minutes 68 --no-progress --threads 1
cp -r runs/demo_v2 runs/demo_v2a
# run B (demo-pixb, network v2): started with --steps 900, stopped at step 215 and resumed with the same
# command and --steps 1300 --max-minutes 45 (ran to step 1300)
online3r-train-demo train --pool runs/pool_synth --out runs/demo_v2b --preset demo-pixb --init-from runs/demo_v2a/last.pt \
    --steps 1300 --batch 8 --lr 4e-4 --warmup 30 --curriculum.start 0.5 --curriculum.full-at 0.3 \
    --eval-pool runs/pool_val_synth --eval-every 150 --eval-pairs 16 --ckpt-every 25 --log-every 10 \
    --max-minutes 45 --no-progress --threads 1
online3r-train-demo export --run runs/demo_v2b --out model/weights/demo.safetensors
online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val_synth --pairs 96 --json runs/eval_v2_synth.json
online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val_neon --pairs 64 --json runs/eval_v2_neon.json
online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val_lowtex --pairs 64 --json runs/eval_v2_lowtex.json
online3r-train-demo track --weights model/weights/demo.safetensors --sequence app/demo_sequence --json runs/track_v2.json
online3r-train-demo track --oracle --sequence app/demo_sequence --json runs/track_oracle_v2.json
# the previous network (v1), same pairs, for the comparison in docs/demo_network_training.md:
online3r-train-demo eval --weights OLD/demo.safetensors --pool runs/pool_val_synth --pairs 96 --json runs/eval_v1_synth.json
online3r-train-demo card --weights model/weights/demo.safetensors --evals synth=runs/eval_v2_synth.json \
    neon=runs/eval_v2_neon.json lowtex=runs/eval_v2_lowtex.json --log runs/demo_v2b/log.jsonl \
    --tracks demo-network=runs/track_v2.json oracle=runs/track_oracle_v2.json --notes training/card_notes.md \
    --commands training/card_commands.sh --hardware "a shared 2-core Intel Xeon CPU (torch 2.13 CPU, 1 thread, nice 19, load average 1-5)"
online3r-synth --out app/demo_sequence --seed 4242 --frames 150 --width 128 --height 96 --family apartment --no-cloud

# long3 (2026-12-13). probe_q0: the v2 network, 400 steps without the Q loss
online3r-train-demo train --pool runs/pool_synth --out runs/probe_q0 --init-weights model/weights/demo.safetensors \
    --steps 400 --batch 8 --lr 2e-4 --warmup 20 --q-weight 0 --ckpt-every 25 --log-every 10 --max-minutes 16 \
    --no-progress --threads 1
# decomposition of the matching figure (ground-truth pointmaps; projective matching alone)
online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val_synth --pairs 96 --decompose \
    --json runs/eval3_bundled_synth.json
# the long run (runs/long3): from probe_q0's weights, fresh optimizer, no curriculum; first process with --steps 2400,
# resumed at step 369 with --steps 2000 and at step 621 with --steps 2700 (re-planned for the measured load);
# phase 1 without the Q loss to step 2300, phase 2 with it to the end (runs/long3c.sh ran both, with --max-minutes
# computed so that phase 1 ended by 20:20 UTC and phase 2 by 20:37 at the latest)
COMMON="--pool runs/pool_synth --out runs/long3 --preset demo-pixb --init-from runs/probe_q0/last.pt --steps 2700 \
 --batch 8 --lr 3e-4 --warmup 30 --curriculum.start 1.0 --eval-pool runs/pool_val_synth --eval-every 300 \
 --eval-pairs 16 --ckpt-every 20 --log-every 20 --no-progress --threads 1"
nice -n 19 online3r-train-demo train $COMMON --q-weight 0 --stop-at 2300
nice -n 19 online3r-train-demo train $COMMON --q-weight 1
online3r-train-demo export --run runs/long3 --out model/weights/demo.safetensors
for pool in synth:96 neon:64 lowtex:64; do
  online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val_${pool%:*} --pairs ${pool#*:} --decompose \
      --json runs/eval3_export_${pool%:*}.json
done
online3r-train-demo track --weights model/weights/demo.safetensors --sequence app/demo_sequence --json runs/track3_export.json
online3r-train-demo track --weights model/weights/demo.safetensors --sequence app/demo_sequence --q-conf 0 \
    --json runs/track3_export_q0.json
online3r-train-demo card --weights model/weights/demo.safetensors --evals synth=runs/eval3_export_synth.json \
    neon=runs/eval3_export_neon.json lowtex=runs/eval3_export_lowtex.json --log runs/long3/log.jsonl \
    --tracks demo-network=runs/track3_export.json demo-network-gate-off-diagnostic=runs/track3_export_q0.json \
    oracle=runs/track_oracle_v2.json --notes training/card_notes.md --commands training/card_commands.sh \
    --evaluated "the long3 export (2026-12-13), before the descriptor path: its pointmap and rotation rows are the bundled network's, its descriptor, matching and stage-2 rows are not (those are in Measured results above)" \
    --hardware "a shared 2-core Intel Xeon CPU (Sapphire Rapids; torch 2.13 CPU, 1 thread, nice 19, load average 1-7)"
# bf16 speed (side by side, 1 thread, demo-pixb, batch 8): a one-off script timing interleaved steps of two copies
# of the same network, fp32 and under torch.autocast("cpu", dtype=torch.bfloat16) (docs/demo_network_training.md)

# The bundled network (2026-12-18): long3 + the descriptor path and the detached confidence head (trunk frozen)
online3r-train-demo pool --out runs/pool_ft --capacity 1024 --seed 41
online3r-train-demo descpath --weights model/weights/demo.safetensors --pool runs/pool_ft --out runs/descpath/demo.safetensors \
    --settings.steps 200 --settings.no-train-descriptors
cp runs/descpath/demo.safetensors runs/descpath/demo.json model/weights/
online3r-train-demo pool --out runs/pool_val --capacity 192 --seed 977
online3r-train-demo pool --out runs/pool_val_neon --capacity 64 --seed 978 --family neon
online3r-train-demo pool --out runs/pool_val_lowtex --capacity 64 --seed 979 --family lowtex
for pool in pool_val:96 pool_val_neon:64 pool_val_lowtex:64; do
  online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/${pool%:*} --pairs ${pool#*:} --decompose
done
online3r-train-demo track --weights model/weights/demo.safetensors --calibrated
# then "prompt_tokens": 2 added to the config in model/weights/demo.json by hand (2026-12-18)

# Prepared GPU run (one command; makes its own data on the machine's CPU cores, then trains on CUDA, ~10 min;
# the Q loss only for the last 15 % of the steps, as on the CPU; not run yet):
online3r-train-demo pool --out runs/pool_gpu --capacity 30000 --workers 15 --seed 11 \
 && online3r-train-demo pool --out runs/pool_val_synth --capacity 192 --seed 22 \
 && online3r-train-demo train --pool runs/pool_gpu --out runs/demo_gpu --preset demo-pixb --device cuda --amp \
    --threads 4 --batch 64 --steps 4000 --lr 5e-4 --warmup 200 --eval-pool runs/pool_val_synth --eval-every 500 \
    --q-weight 0 --stop-at 3400 --max-minutes 7 --no-progress \
 && online3r-train-demo train --pool runs/pool_gpu --out runs/demo_gpu --preset demo-pixb --device cuda --amp \
    --threads 4 --batch 64 --steps 4000 --lr 5e-4 --warmup 200 --eval-pool runs/pool_val_synth --eval-every 500 \
    --q-weight 1 --max-minutes 2 --no-progress
