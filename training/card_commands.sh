# CPU (this session: a shared 2-core machine, one job at a time, 1 torch thread, nice 10)
online3r-train-demo pool --out runs/pool_train --capacity 12000 --family train --seed 1   # stopped at 1984 pairs
online3r-train-demo pool --out runs/pool_val --capacity 128 --family train --seed 2
online3r-train-demo pool --out runs/pool_val_stripes --capacity 128 --family stripes --seed 3
online3r-train-demo train --pool runs/pool_train --out runs/demo_v1 --steps 900 --batch 8 --lr 4e-4 --warmup 60 \
    --curriculum.start 0.3 --curriculum.full-at 0.4 --eval-pool runs/pool_val --eval-every 150 --eval-pairs 16 \
    --ckpt-every 25 --log-every 10 --max-minutes 100 --no-progress   # stopped (SIGTERM) at step 184, then the same
# command resumed it with --max-minutes 78 (ran to step 900); then resumed again with --steps 2200 --max-minutes 32
# (warm restart of the cosine; stopped by the time limit at step 1775)
online3r-train-demo export --run runs/demo_v1 --out model/weights/demo.safetensors
online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val --json runs/eval_train.json
online3r-train-demo eval --weights model/weights/demo.safetensors --pool runs/pool_val_stripes --json runs/eval_stripes.json
online3r-train-demo track --weights model/weights/demo.safetensors --sequence app/demo_sequence --json runs/track_demo.json
online3r-train-demo track --oracle --sequence app/demo_sequence --max-frames 40 --json runs/track_oracle.json
online3r-synth --out app/demo_sequence --seed 4242 --frames 150 --width 128 --height 96 --family apartment --no-cloud

# Continue from the bundled weights alone (fresh optimizer state), e.g. in a later session:
online3r-train-demo train --init-weights model/weights/demo.safetensors --out runs/demo_v2 --steps 2000 --lr 2e-4

# Prepared GPU run (one command; makes its own data on the machine's CPU cores, then trains on CUDA, ~10 min):
online3r-train-demo pool --out runs/pool_gpu --capacity 30000 --workers 15 --seed 11 \
 && online3r-train-demo pool --out runs/pool_val --capacity 128 --seed 2 \
 && online3r-train-demo train --pool runs/pool_gpu --out runs/demo_gpu --device cuda --amp --threads 4 --batch 64 \
    --steps 4000 --lr 5e-4 --warmup 200 --eval-pool runs/pool_val --eval-every 500 --max-minutes 8 --no-progress
