# CPU (this session: a shared 2-core machine, one job at a time, 1 torch thread, nice 19 for the long run)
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
# run B (demo-pixb, the bundled network): started with --steps 900, stopped at step 215 and resumed with the same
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
# the previous bundled network (session 1), same pairs, for the comparison in the notes:
online3r-train-demo eval --weights OLD/demo.safetensors --pool runs/pool_val_synth --pairs 96 --json runs/eval_v1_synth.json
online3r-train-demo card --weights model/weights/demo.safetensors --evals synth=runs/eval_v2_synth.json \
    neon=runs/eval_v2_neon.json lowtex=runs/eval_v2_lowtex.json --log runs/demo_v2b/log.jsonl \
    --tracks demo-network=runs/track_v2.json oracle=runs/track_oracle_v2.json --notes training/card_notes.md \
    --commands training/card_commands.sh --hardware "a shared 2-core Intel Xeon CPU (torch 2.13 CPU, 1 thread, nice 19, load average 1-5)"
online3r-synth --out app/demo_sequence --seed 4242 --frames 150 --width 128 --height 96 --family apartment --no-cloud

# Prepared GPU run (one command; makes its own data on the machine's CPU cores, then trains on CUDA, ~10 min):
online3r-train-demo pool --out runs/pool_gpu --capacity 30000 --workers 15 --seed 11 \
 && online3r-train-demo pool --out runs/pool_val_synth --capacity 192 --seed 22 \
 && online3r-train-demo train --pool runs/pool_gpu --out runs/demo_gpu --preset demo-pixb --device cuda --amp \
    --threads 4 --batch 64 --steps 4000 --lr 5e-4 --warmup 200 --eval-pool runs/pool_val_synth --eval-every 500 \
    --max-minutes 8 --no-progress
