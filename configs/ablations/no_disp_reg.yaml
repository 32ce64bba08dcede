# Table 3 row "w/o disp. reg.": trained without the displacement regularisation loss.
model:
  init_args:
    loss:
      init_args:
        disp_reg: false
