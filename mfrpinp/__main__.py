from mfrpinp.cli import app

app(prog_name="mfrpinp")
