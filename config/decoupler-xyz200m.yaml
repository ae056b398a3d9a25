# pzctl decoupler (paper §3.3): plant[out][in] = fitted model of the compensated stage
format: pzctl-decoupler/1
axes:
- x
- y
- z
ts: 0.0005
filter:
  kind: bessel
  order: 2
  cutoff_hz: 30.0
discretisation: tustin
prune_hz: null
unit_dc: true
plant:
  x:
    x:
      kind: rational13+delay
      k: 0.9634370061237522
      num:
      - 1.0
      - 0.0009349703508921987
      den:
      - 1.0
      - 0.001107267453570899
      - 2.737020807542419e-07
      - 2.4957637786276675e-10
      delay_s: 0.0002277391629290385
    y:
      kind: rational13+delay
      k: -0.011903543256015042
      num:
      - 1.0
      - 0.003349325951227792
      den:
      - 1.0
      - 0.0010243147178094676
      - 2.719899127065627e-07
      - 2.303509609072109e-10
      delay_s: 0.0002556381715195714
    z:
      kind: rational13+delay
      k: 0.0018822514805063308
      num:
      - 1.0
      - 0.003410446352952355
      den:
      - 1.0
      - 0.0010396426245877198
      - 2.725186998560803e-07
      - 2.3390870287098837e-10
      delay_s: 0.00025486816031904173
  y:
    x:
      kind: rational13+delay
      k: -0.010072625681018837
      num:
      - 1.0
      - 0.0038443960874515164
      den:
      - 1.0
      - 0.0011076950984228594
      - 3.269004953440243e-07
      - 3.008865982960877e-10
      delay_s: 0.0002504128130387592
    y:
      kind: rational13+delay
      k: 0.9785124765546709
      num:
      - 1.0
      - 0.010652769365576518
      den:
      - 1.0
      - 0.012785231375841425
      - 8.545343770791342e-07
      - 3.6041696444240845e-09
      delay_s: 0.0002554918208739072
    z:
      kind: rational13+delay
      k: 0.0018822629712243384
      num:
      - 1.0
      - 0.0033996212123206544
      den:
      - 1.0
      - 0.001039915461746527
      - 3.2470025453903764e-07
      - 2.8194274498690427e-10
      delay_s: 0.00025530176039710486
  z:
    x:
      kind: rational13+delay
      k: 0.0029203374218005674
      num:
      - 1.0
      - 0.0037790721574365864
      den:
      - 1.0
      - 0.0010597058361941634
      - 1.4662550845670637e-07
      - 1.1135930062661205e-10
      delay_s: 0.00025417680651724074
    y:
      kind: rational13+delay
      k: 0.0028421538657749006
      num:
      - 1.0
      - 0.0032874401840235845
      den:
      - 1.0
      - 0.0009702044347262809
      - 1.4272773912457815e-07
      - 1.0098729938893305e-10
      delay_s: 0.0002648346479610993
    z:
      kind: rational13+delay
      k: 0.9704964850253008
      num:
      - 1.0
      - 0.010725111162313436
      den:
      - 1.0
      - 0.012552121231360533
      - 5.473128927076709e-07
      - 1.3402405498816603e-09
      delay_s: 0.0002621660188596234
coupling:
  x:
    y:
      kind: rational11+delay
      k: -0.012353109936059257
      num:
      - 1.0
      - 0.003184609117150656
      den:
      - 1.0
      - 0.0004345464902555062
      delay_s: 0.0003099949605227625
    z:
      kind: rational11+delay
      k: 0.0019496796397914062
      num:
      - 1.0
      - 0.0033092558584765035
      den:
      - 1.0
      - 0.0005773322963070115
      delay_s: 0.00022318103824228963
  y:
    x:
      kind: rational11+delay
      k: -0.010563570313640401
      num:
      - 1.0
      - 0.0047105815329751225
      den:
      - 1.0
      - 0.0011556928238174605
      delay_s: 5.2330128613402404e-18
    z:
      kind: rational11+delay
      k: 0.0019886441028838177
      num:
      - 1.0
      - 0.004086832519524357
      den:
      - 1.0
      - 0.0010345432103200654
      delay_s: 5.648891366367639e-20
  z:
    x:
      kind: rational11+delay
      k: 0.0030784321442118355
      num:
      - 1.0
      - 0.004558360278328836
      den:
      - 1.0
      - 0.0011123894191958645
      delay_s: 6.443881337871232e-23
    y:
      kind: rational11+delay
      k: 0.0030214732714740388
      num:
      - 1.0
      - 0.0038175942786466245
      den:
      - 1.0
      - 0.0008738902287558838
      delay_s: 5.7262886563040295e-05
check:
  closed_loop_max_abs_pole: 0.9636222586524394
  n_closed_loop_poles: 49
  controller_max_abs_pole: 0.9013153070778546
  n_states: 20
  sensitivity_peak: 1.2271427934131138
  notes:
  - 'G_d^-1[x]: improper or unstable, DC inverse 1/k used (k normalised to 1)'
  - 'G_d^-1[y]: improper or unstable, DC inverse 1/k used (k normalised to 1)'
  - 'G_d^-1[z]: improper or unstable, DC inverse 1/k used (k normalised to 1)'
meta:
  identified_with: multisine
  sweep:
    n_period: 8192
    f_lo: 0.25
    f_hi: 450.0
    n_lines: 56
    rms_um: 6.0
    skip: 1
    periods: 2
    pre_s: 20.0
    fit_hi: 450.0
    fit_hi_allpass: 100.0
    rational_order:
    - 1
    - 3
  ident:
    n_k: 1000
    n_t: 12
    n_play: 10
    n_sup: 6
    delay: 0
    ridge: 1.0e-09
    min_excitation: 0.02
    first_swap_after: 0
  model_kind: rational
  stage_config: config/xyz200m-sim.yaml
  rate_hz: 2000.0
