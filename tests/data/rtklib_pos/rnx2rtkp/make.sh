#!/bin/sh
# Regenerate the rnx2rtkp_*.pos files of this folder from the NovAtel OEMV sample, with Debian's
# rtklib 2.4.3 b34 (apt-get install rtklib): convbin -> RINEX, then rnx2rtkp in each output mode.
# Usage: make.sh OUTDIR   (tests/test_rtklib_pos.py runs it into a temporary folder when
# rnx2rtkp is installed and compares every file byte for byte with the committed ones).
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=$(mkdir -p "$1" && cd "$1" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"
cp "$here/../../novatel/rtklib_oemv_200911218.gps" oemv.gps
convbin -r nov -o oemv.obs -n oemv.nav oemv.gps >/dev/null 2>&1
end="-te 2009/12/18 23:07:19"             # the first 20 epochs keep the files small
rover="oemv.obs oemv.nav"                 # single-point positioning (-p 0)
pair="oemv.obs oemv.obs oemv.nav"         # kinematic (-p 2) with the rover's own data as base: a zero baseline
base="-r -3869296.0 3436570.0 3717374.0"  # that base's ECEF position (m)
run() { name=$1; shift; rnx2rtkp $end "$@" -o "$out/rnx2rtkp_$name.pos" 2>/dev/null; }
conf() { printf '%s\n' "$@" > opts.conf; }
run llh_tow -p 0 $rover
run llh_cal -p 0 -t $rover
run llh_utc -p 0 -t -u $rover
run llh_dec6 -p 0 -t -d 6 $rover
run llh_dms -p 0 -g $rover
run llh_dms_cal -p 0 -g -t $rover
run llh_dms_sep -p 0 -g -s , $rover
run llh_sep_tow -p 0 -s , $rover
run llh_sep_cal -p 0 -t -s , $rover
run xyz_tow -p 0 -e $rover
run xyz_sep_cal -p 0 -e -t -s , $rover
conf "out-timeform=tow"
run llh_conf -k opts.conf -p 0 $rover
conf "out-timeform=tow" "out-height=geodetic"
run llh_geodetic -k opts.conf -p 0 $rover
conf "out-timeform=tow" "out-height=geodetic"
run llh_geodetic_dms_sep -k opts.conf -p 0 -g -s , $rover
conf "out-timesys=jst" "out-timeform=hms"
run llh_jst -k opts.conf -p 0 $rover
conf "out-outhead=off" "out-timeform=tow"
run llh_nohead -k opts.conf -p 0 $rover
conf "out-outvel=on" "out-timeform=tow"
run llh_vel -k opts.conf -p 0 $rover
run llh_dms_vel -k opts.conf -p 0 -g $rover
run xyz_vel -k opts.conf -p 0 -e $rover
run kin_llh -p 2 $base $pair
run kin_xyz -p 2 -e $base $pair
run kin_enu -p 2 -a $base $pair
run kin_enu_dms_sep -p 2 -a -g -s , $base $pair
run kin_enu_avgbase -p 2 -a $pair
conf "out-outvel=on" "pos1-dynamics=on" "out-timeform=tow"
run kin_llh_vel -k opts.conf -p 2 $base $pair
run kin_enu_vel -k opts.conf -p 2 -a $base $pair
rnx2rtkp $end -p 0 -n $rover -o "$out/rnx2rtkp_nmea.nmea" 2>/dev/null
