"""Log writers in the ecosystem's formats (ULog: :mod:`pmrac_mav.logs.ulog`)."""
