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
      k: 0.9622901099581836
      num:
      - 1.0
      - 0.0008912486284623471
      den:
      - 1.0
      - 0.0010596056029920683
      - 2.718125895420512e-07
      - 2.38429979063176e-10
      delay_s: 0.00022686855104539274
    y:
      kind: rational13+delay
      k: -0.011889691306860682
      num:
      - 1.0
      - 0.0033557554510485715
      den:
      - 1.0
      - 0.0010254783821489536
      - 2.7202247641190445e-07
      - 2.3061856708111422e-10
      delay_s: 0.00025563500961084114
    z:
      kind: rational13+delay
      k: 0.001879986085291771
      num:
      - 1.0
      - 0.0034172695628081895
      den:
      - 1.0
      - 0.0010408852675583302
      - 2.72553207478905e-07
      - 2.341946683756804e-10
      delay_s: 0.000254859293446653
  y:
    x:
      kind: rational13+delay
      k: -0.010060338328931641
      num:
      - 1.0
      - 0.00385208947205354
      den:
      - 1.0
      - 0.0011090114754355733
      - 3.269403331535008e-07
      - 3.01249489882606e-10
      delay_s: 0.000250394093941088
    y:
      kind: rational13+delay
      k: 0.9752106245076736
      num:
      - 1.0
      - 0.01015267817595348
      den:
      - 1.0
      - 0.012160287686104212
      - 8.25538070616762e-07
      - 3.4273121200031236e-09
      delay_s: 0.00025520277811793673
    z:
      kind: rational13+delay
      k: 0.001880055416764469
      num:
      - 1.0
      - 0.003406195326761544
      den:
      - 1.0
      - 0.0010411108289382202
      - 3.2473835823334567e-07
      - 2.8227179804535516e-10
      delay_s: 0.000255300670452697
  z:
    x:
      kind: rational13+delay
      k: 0.002916151438120331
      num:
      - 1.0
      - 0.003788125070201486
      den:
      - 1.0
      - 0.0010614288602315675
      - 1.4666779732006977e-07
      - 1.1156477845710419e-10
      delay_s: 0.00025412175901257794
    y:
      kind: rational13+delay
      k: 0.002838749252802544
      num:
      - 1.0
      - 0.0032940895724290816
      den:
      - 1.0
      - 0.0009715569197327758
      - 1.427564153336266e-07
      - 1.0114769043401301e-10
      delay_s: 0.00026481321377916465
    z:
      kind: rational13+delay
      k: 0.9671871326526891
      num:
      - 1.0
      - 0.010158234833598784
      den:
      - 1.0
      - 0.01186525645407278
      - 5.235972052572555e-07
      - 1.2673967996288019e-09
      delay_s: 0.00026167182837833625
coupling:
  x:
    y:
      kind: rational11+delay
      k: -0.012353619245968062
      num:
      - 1.0
      - 0.0031844296344784757
      den:
      - 1.0
      - 0.00043460771336011555
      delay_s: 0.00030990048761713043
    z:
      kind: rational11+delay
      k: 0.0019497334905784099
      num:
      - 1.0
      - 0.0033092364654001205
      den:
      - 1.0
      - 0.0005775155236197475
      delay_s: 0.00022303114340254169
  y:
    x:
      kind: rational11+delay
      k: -0.010563478796095557
      num:
      - 1.0
      - 0.004710858066488898
      den:
      - 1.0
      - 0.0011558266369099865
      delay_s: 7.184139767168783e-20
    z:
      kind: rational11+delay
      k: 0.0019887477147754237
      num:
      - 1.0
      - 0.00408649262655101
      den:
      - 1.0
      - 0.0010344577725034526
      delay_s: 7.509378245303666e-20
  z:
    x:
      kind: rational11+delay
      k: 0.003077514175719155
      num:
      - 1.0
      - 0.0045612720465267684
      den:
      - 1.0
      - 0.0011134320737731932
      delay_s: 6.686028528402782e-23
    y:
      kind: rational11+delay
      k: 0.0030215411468862588
      num:
      - 1.0
      - 0.0038175308541362365
      den:
      - 1.0
      - 0.0008739146575108621
      delay_s: 5.725832972818562e-05
check:
  closed_loop_max_abs_pole: 0.9636260938346989
  n_closed_loop_poles: 45
  controller_max_abs_pole: 0.9013153070778546
  n_states: 16
  sensitivity_peak: 1.2277676199969514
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
